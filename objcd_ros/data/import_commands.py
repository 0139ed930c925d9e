"""CLI: ``objcd import socd``: other annotation formats into ours (docs/real-data.md)."""
from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``objcd import FORMAT ...``."""
    p = sub.add_parser("import", help="convert another dataset format into ours (socd)",
                       description="Convert annotated pairs of another format into the OBJCD pair format "
                                   "(docs/dataset.md), ready for objcd validate / train / eval.")
    fmt = p.add_subparsers(dest="format", metavar="FORMAT", help="the source format")
    s = fmt.add_parser("socd", help="the authors' SOCD / CARLA-OBJCD annotations",
                       description="ROOT/annotations/{split}{viewpoint}.json, images and instmasks/ of the "
                                   "authors' dataset tools (old entry = map keyframe, new entry = live frame).")
    s.add_argument("root", help="SOCD dataset root (holds annotations/)")
    s.add_argument("--split", default="test", help="train, val or test (default test)")
    s.add_argument("--viewpoint", default="1,2,3,4", help="viewpoint sets, comma list (default 1,2,3,4)")
    s.add_argument("--out", required=True, help="output dataset folder")
    s.add_argument("--fov", type=float, default=90.0,
                   help="horizontal field of view of the cameras in degrees, for K (CARLA's default 90)")
    s.add_argument("--link", action="store_true", help="symlink the images instead of copying them")
    s.add_argument("--no-estimate-f", action="store_true",
                   help="do not estimate F from the images (SOCD has no poses; objcd train needs F)")
    s.add_argument("--overwrite", action="store_true", help="replace an existing --out folder")
    s.set_defaults(func=_socd)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def _socd(args: argparse.Namespace) -> int:
    from .camera import parse_sets
    from .socd import import_socd

    try:
        vps = parse_sets(args.viewpoint)
    except ValueError:
        raise ValueError(f"--viewpoint must be a non-empty subset of 1,2,3,4, got {args.viewpoint!r}") from None
    stats = import_socd(Path(args.root), Path(args.out), args.split, vps, args.fov, args.link, args.overwrite,
                         estimate_f=not args.no_estimate_f)
    for line in stats.lines():
        print(line)
    print(f"wrote {args.out} (check it with: objcd validate {args.out})")
    return 0

"""CLI subcommands of the data package: synth, synth-bag, synth-report, validate."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    """Add the data subcommands."""
    p = sub.add_parser("synth", help="generate a synthetic OBJCD pair dataset",
                       description="Render CARLA-OBJCD-like street-scene pairs (map t0 / live t1) "
                                   "into the on-disk format of docs/dataset.md.")
    p.add_argument("--out", required=True, help="output dataset folder")
    p.add_argument("--pairs", type=int, default=100, help="number of pairs (default 100)")
    p.add_argument("--sets", default="1,2,3,4", help="viewpoint sets, e.g. 1,2,3,4 (default)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--size", default="512x256", help="image size WxH (default 512x256)")
    p.add_argument("--start", type=int, default=0, help="first location index (for splits)")
    p.add_argument("--depth", action="store_true", help="also write 16-bit depth maps (mm)")
    p.add_argument("--min-area", type=int, default=40, help="visible pixels to annotate an object")
    p.add_argument("--changes", default="0.7,0.09,0.09,0.12",
                   help="slot shares unchanged,removed,added,replaced (default 0.7,0.09,0.09,0.12)")
    p.add_argument("--density", type=float, default=1.0, help="object density factor")
    p.add_argument("--town", type=int, choices=(0, 1, 2), default=0,
                   help="texture set: 0 all (default); 1 and 2 disjoint halves, e.g. train on 1, test on 2")
    p.add_argument("--reuse", default="paper",
                   help="share of objects that are catalogue models (look-alikes): low, paper (default), "
                        "high or a number in [0, 1]; 0 makes every object unique (benchmark v1)")
    p.add_argument("--no-clutter", action="store_true", help="no trees, hedges, pillars or awnings")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_synth)

    p = sub.add_parser("synth-bag", help="write rosbag2 bags of a map run and a later drive with changes",
                       description="Render a drive along a synthetic street: a map run (keyframes) in "
                                   "DIR/map and a drive a day later at 10 Hz in DIR/drive, plus the ground "
                                   "truth DIR/ground_truth.json. --single writes both runs into one bag DIR.")
    p.add_argument("--out", required=True, help="output folder (its map/ and drive/ must not exist)")
    p.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--size", default="384x192", help="image size WxH (default 384x192)")
    p.add_argument("--live-frames", type=int, default=20, help="drive frames at 10 Hz (default 20)")
    p.add_argument("--keyframe-spacing", type=float, default=3.0, help="map keyframe spacing, m")
    p.add_argument("--speed", type=float, default=6.0, help="drive speed, m/s")
    p.add_argument("--bad-frames", action="store_true",
                   help="mix in drive frames to be skipped: unknown encoding, truncated data, no keyframe nearby")
    p.add_argument("--detections", action="store_true",
                   help="also write the ground-truth boxes as vision_msgs/Detection2DArray (external detections)")
    p.add_argument("--single", action="store_true",
                   help="one bag OUT with both runs (the map run a day earlier) instead of OUT/map + OUT/drive")
    p.add_argument("--sidecar", default=None,
                   help="ground-truth JSON path (default OUT/ground_truth.json, with --single OUT.gt.json)")
    p.set_defaults(func=_synth_bag)

    p = sub.add_parser("synth-report", help="benchmark statistics and trivial-matcher accuracy per set")
    p.add_argument("dir", help="dataset folder")
    p.add_argument("--limit", type=int, default=None, help="use the first N pairs only")
    p.set_defaults(func=_report)

    p = sub.add_parser("validate", help="check a dataset folder and report every problem")
    p.add_argument("dir", help="dataset folder")
    p.add_argument("--no-pixels", action="store_true", help="skip the mask/box pixel checks (faster)")
    p.add_argument("--max-problems", type=int, default=200, help="print at most N problems")
    p.set_defaults(func=_validate)


def _shares(text: str):
    from .scene import ChangeShares

    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise ValueError(f"--changes must be 4 comma-separated numbers, got {text!r}") from None
    if len(vals) != 4:
        raise ValueError(f"--changes must be 4 comma-separated numbers, got {text!r}")
    shares = ChangeShares(*vals)
    shares.probabilities()
    return shares


def _synth(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from .camera import parse_sets, parse_size
    from .dataset import DatasetWriter
    from .generator import SynthConfig, generate_pairs

    sets = parse_sets(args.sets)
    w, h = parse_size(args.size)
    if args.pairs < 1:
        raise ValueError("--pairs must be >= 1")
    from .catalogue import parse_reuse

    reuse = parse_reuse(args.reuse)
    cfg = SynthConfig(width=w, height=h, min_area=args.min_area, shares=_shares(args.changes),
                      density=args.density, town=args.town, reuse=reuse, clutter=not args.no_clutter)
    gen = {"seed": args.seed, "sets": list(sets), "start": args.start, **cfg.as_dict()}
    t0 = time.perf_counter()
    try:
        wr = DatasetWriter(args.out, generator=gen, with_depth=args.depth, overwrite=args.overwrite)
    except FileExistsError as exc:
        raise ValueError(str(exc)) from None
    with wr:
        for s in tqdm(generate_pairs(args.seed, args.pairs, sets, cfg, args.start), total=args.pairs,
                      unit="pair", disable=args.no_progress, file=sys.stderr):
            wr.write(s)
    dt = time.perf_counter() - t0
    print(f"wrote {wr.count} pairs to {args.out} in {dt:.1f} s ({wr.count / dt:.1f} pairs/s)")
    return 0


def _synth_bag(args: argparse.Namespace) -> int:
    from .synth_bag import BagConfig, write_demo_bag, write_demo_bags
    from .camera import parse_size

    w, h = parse_size(args.size)
    for what, path in (("--out", args.out), ("--sidecar", args.sidecar)):
        if path and not Path(path).resolve().parent.is_dir():
            raise ValueError(f"{what} {path}: folder {Path(path).resolve().parent} does not exist")
    cfg = BagConfig(width=w, height=h, live_frames=args.live_frames, keyframe_spacing=args.keyframe_spacing,
                    speed=args.speed, seed=args.seed, storage=args.storage, bad_frames=args.bad_frames,
                    detections=args.detections)
    try:
        info = (write_demo_bag if args.single else write_demo_bags)(args.out, cfg, args.sidecar)
    except FileExistsError as exc:
        raise ValueError(str(exc)) from None
    where = args.out if args.single else f"{info['map']} and {info['drive']}"
    bad = f", {info['bad_frames']} bad frames" if info["bad_frames"] else ""
    print(f"wrote {info['messages']} messages ({info['keyframes']} keyframes, {info['live_frames']} live frames"
          f"{bad}) to {where} ({info['bytes'] / 1e6:.1f} MB, {args.storage}); ground truth: {info['sidecar']}")
    return 0


def _report(args: argparse.Namespace) -> int:
    from pathlib import Path

    from .dataset import INDEX_FILE, load_dataset
    from .report import compute_report, format_report
    from .validate import validate_dataset

    if not (Path(args.dir) / INDEX_FILE).is_file():
        raise FileNotFoundError(f"{Path(args.dir) / INDEX_FILE} not found (is {args.dir} a dataset?)")
    # malformed data: the validator's FILE:LINE: FIELD: message lines, never a traceback
    problems = validate_dataset(args.dir, check_pixels=False, check_files=False)
    if problems:
        for p in problems[:50]:
            print(p, file=sys.stderr)
        print(f"{args.dir}: {len(problems)} problem(s); run `objcd validate {args.dir}`", file=sys.stderr)
        return 1
    ds = load_dataset(args.dir)
    print(format_report(compute_report(ds, args.limit), ds.categories))
    return 0


def _validate(args: argparse.Namespace) -> int:
    from .validate import validate_dataset

    problems = validate_dataset(args.dir, check_pixels=not args.no_pixels)
    for p in problems[: args.max_problems]:
        print(p)
    if len(problems) > args.max_problems:
        print(f"... and {len(problems) - args.max_problems} more problems")
    if problems:
        print(f"{args.dir}: {len(problems)} problem(s)", file=sys.stderr)
        return 1
    print(f"{args.dir}: ok")
    return 0

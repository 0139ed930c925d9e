"""Training data: datasets in our on-disk format, rendered once when the config asks for synth data."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Iterator, List

import numpy as np
import torch

SYNTH_KEYS = {"pairs", "seed", "sets", "size", "town", "start", "density", "min_area"}


def prepare_dataset(spec: Any, out: Path) -> Path:
    """A dataset folder for ``spec``: the folder itself, or synth settings rendered into ``out`` once."""
    if isinstance(spec, str):
        p = Path(spec)
        if not (p / "pairs.jsonl").is_file():
            raise FileNotFoundError(f"{p} is not a dataset folder (no pairs.jsonl)")
        return p
    if not isinstance(spec, dict):
        raise ValueError(f"data must be a dataset folder or a mapping of synth settings, got {spec!r}")
    unknown = sorted(set(spec) - SYNTH_KEYS)
    if unknown:
        raise ValueError(f"unknown synth data keys: {unknown} (known: {sorted(SYNTH_KEYS)})")
    if (out / "pairs.jsonl").is_file() and (out / ".complete").is_file():
        return out
    from ..data.camera import parse_sets, parse_size
    from ..data.dataset import DatasetWriter
    from ..data.generator import SynthConfig, generate_pairs

    w, h = parse_size(str(spec.get("size", "512x256")))
    sets = parse_sets(str(spec.get("sets", "1,2,3,4")))
    cfg = SynthConfig(width=w, height=h, town=int(spec.get("town", 0)), density=float(spec.get("density", 1.0)),
                      min_area=int(spec.get("min_area", 40)))
    seed, pairs, start = int(spec.get("seed", 0)), int(spec.get("pairs", 64)), int(spec.get("start", 0))
    gen = {"seed": seed, "sets": list(sets), "start": start, **cfg.as_dict()}
    with DatasetWriter(out, generator=gen, overwrite=True) as wr:
        for s in generate_pairs(seed, pairs, sets, cfg, start):
            wr.write(s)
    (out / ".complete").write_text("ok\n")
    return out


class PairDataset(torch.utils.data.Dataset):
    """Training pairs (``OBJCDNet.forward`` dicts) read from a dataset folder."""

    def __init__(self, root: Path, masks: bool = False) -> None:
        from ..data.dataset import load_dataset

        self.ds = load_dataset(root, load_depth=False)
        self.masks = masks

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, i: int) -> Dict[str, Any]:
        from .batch import training_pair

        s = self.ds[i]
        if not self.masks:
            s.instances0 = s.instances1 = None
        return training_pair(s)


class EpochSampler(torch.utils.data.Sampler):
    """An endless index stream: a seeded permutation per epoch, starting at ``offset``
    samples into the stream (so a resumed run reads exactly what it would have read)."""

    def __init__(self, n: int, seed: int, offset: int = 0) -> None:
        if n < 1:
            raise ValueError("the training dataset is empty")
        self.n, self.seed, self.offset = n, seed, offset

    def __iter__(self) -> Iterator[int]:
        pos = self.offset
        while True:
            epoch, k = divmod(pos, self.n)
            perm = np.random.default_rng([self.seed, epoch]).permutation(self.n)
            for i in perm[k:]:
                yield int(i)
            pos = (epoch + 1) * self.n

    def __len__(self) -> int:  # pragma: no cover - endless
        return 2 ** 62


def collate(batch: List[Dict[str, Any]]) -> List[Dict[str, Any]]:
    return list(batch)

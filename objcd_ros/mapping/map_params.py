"""The object map's thresholds from a file: the node's ``map_params`` parameter (and ``objcd map
build|update --params`` when the change node's parameter file names one).

The file is YAML (or JSON): a mapping of ``MapConfig`` names (``track_gate``, or ``map_track_gate``)
to values, checked like ``--set NAME=VALUE`` (type and range); an unknown name, a bad value, a
file that is not such a mapping or longer than ``MAX_BYTES`` is a ValueError with one line naming
the file.
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional

from .config import MapConfig, map_field, set_value

MAX_BYTES = 1 << 20


def load_map_params(path: str, cfg: Optional[MapConfig] = None) -> MapConfig:
    """``cfg`` (the defaults when None) with the thresholds of the file at ``path`` set."""
    import yaml

    cfg = MapConfig() if cfg is None else cfg
    p = Path(path)
    try:
        if p.stat().st_size > MAX_BYTES:
            raise ValueError(f"{path}: map_params file larger than {MAX_BYTES} bytes")
        with open(p, "rb") as fh:
            data = yaml.safe_load(fh.read(MAX_BYTES + 1))
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the map_params file ({exc.strerror or exc})") from None
    except yaml.YAMLError as exc:
        raise ValueError(f"{path}: not YAML ({' '.join(str(exc).split())[:200]})") from None
    if data is None:
        return cfg
    if not isinstance(data, dict):
        raise ValueError(f"{path}: map_params must be a mapping of map threshold names to values")
    for name, value in data.items():
        f = map_field(str(name))
        if not f:
            raise ValueError(f"{path}: unknown map threshold {name!r} (docs/map.md, Thresholds)")
        if isinstance(value, (dict, list)) or value is None:
            raise ValueError(f"{path}: {name} needs a number, got {value!r}")
        try:
            set_value(cfg, f, value)
        except ValueError as exc:
            raise ValueError(f"{path}: {str(exc).replace('--set ', '')}") from None
    return cfg

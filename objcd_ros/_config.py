"""Small helpers shared by the project's dataclass configs (model, training)."""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Dict, Mapping, Type, TypeVar, Union

T = TypeVar("T")


def strict_from_dict(cls: Type[T], d: Mapping[str, Any], what: str) -> T:
    """``cls(**d)`` for a dataclass; unknown keys are an error naming them."""
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(d) - names)
    if unknown:
        raise ValueError(f"unknown {what} keys: {unknown}")
    return cls(**dict(d))


def read_yaml_mapping(path: Union[str, Path], what: str) -> Dict[str, Any]:
    """The top-level mapping of a YAML/JSON file; a clear error when missing or not a mapping."""
    import yaml

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    data = yaml.safe_load(path.read_text()) or {}
    if not isinstance(data, dict):
        raise ValueError(f"{what} {path} is not a mapping")
    return data

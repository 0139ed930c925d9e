"""The parameter table of docs/node.md, generated from ``params.PARAMS`` (rclpy-free).

``python -m objcd_ros.pipeline.params_doc`` prints it; test/test_docs.py checks that
the page holds exactly these rows, so the table cannot drift from the declared
parameters (name, type, default, range or choices, run time, description).
"""
from __future__ import annotations

from typing import Any, List

from .params import MODEL_OWN, PARAMS, Param

HEADER = ["| parameter | type | default | range / choices | run time | meaning |",
          "|---|---|---|---|---|---|"]


def _default(p: Param) -> str:
    if p.type is bool:
        return f"`{str(p.default).lower()}`"
    if p.type is str and p.default == "":
        return '`""`'
    return f"`{p.default}`"


def _limits(p: Param) -> str:
    if p.range is not None:
        lo, hi = (p.type(v) for v in p.range)
        return f"[{lo}, {hi}]" + (f" or {MODEL_OWN:g}" if p.model_own else "")
    if p.choices is not None:
        return ", ".join('""' if c == "" else c for c in p.choices)
    if p.pattern is not None:
        return "`" + p.pattern.replace("|", "\\|") + "`"
    return ""


def row(name: str, p: Param) -> str:
    """One markdown table row of parameter ``name``."""
    cells: List[Any] = [f"`{name}`", p.type.__name__, _default(p), _limits(p), "yes" if p.runtime else "",
                        p.description.replace("|", "/")]
    return "| " + " | ".join(str(c) for c in cells) + " |"


def markdown_table() -> str:
    """The whole table, header first, in declaration order."""
    return "\n".join(HEADER + [row(n, p) for n, p in PARAMS.items()])


if __name__ == "__main__":
    print(markdown_table())

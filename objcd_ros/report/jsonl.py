"""JSON Lines files read with bounded memory (change reports, landmark exports): hostile input.

A line is read at most ``max_line_bytes`` + 1 bytes at a time, so a file without newlines costs
no more than one capped line; the file as a whole is refused above ``max_file_bytes`` before a byte
of it is parsed (the records are kept in memory by the callers). Every problem is a ValueError
naming FILE:LINE.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterator, Optional, Tuple

MAX_LINE_BYTES = 16 << 20  # one record; a longer line is refused, not read
MAX_FILE_BYTES = 4 << 30  # a change report of ~10 million records


def json_lines(path: str | Path, max_line_bytes: int = MAX_LINE_BYTES,
               max_file_bytes: Optional[int] = MAX_FILE_BYTES) -> Iterator[Tuple[int, Any]]:
    """(line number, parsed value) of every non-blank line of a JSON Lines file."""
    p = Path(path)
    if max_file_bytes is not None and p.stat().st_size > max_file_bytes:
        raise ValueError(f"{p}: larger than {_size(max_file_bytes)}, not read")
    with p.open("rb") as fh:
        for i, raw in enumerate(iter(lambda: fh.readline(max_line_bytes + 1), b""), 1):
            if len(raw) > max_line_bytes:
                raise ValueError(f"{p}:{i}: line longer than {_size(max_line_bytes)}")
            if not raw.strip():
                continue
            try:
                value = json.loads(raw)
            except (json.JSONDecodeError, UnicodeDecodeError) as exc:
                raise ValueError(f"{p}:{i}: not JSON ({getattr(exc, 'msg', exc)})") from None
            yield i, value


def _size(n: int) -> str:
    return f"{n >> 20} MB" if n >= 1 << 20 else f"{n} bytes"

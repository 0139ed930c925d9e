"""Change reports and landmark exports are read with bounded memory (docs/robustness.md): `objcd map
eval --report` and `objcd report` refuse a line longer than the cap (a file without a newline
included) in one line naming FILE:LINE, without reading the file into memory, and refuse a file
larger than the file cap before reading it."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from objcd_ros.report import jsonl
from objcd_ros.report.changes import MAX_RECORD_BYTES, read_report

from test_mapping_evaluate import ground_truth, landmarks

PEAK = ("import resource, sys\nfrom objcd_ros.cli import main\nrc = main(sys.argv[1:])\n"
        "print('PEAK_KB', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr)\nsys.exit(rc)\n")


def _files(tmp_path):
    gt, lm = tmp_path / "gt.json", tmp_path / "map.jsonl"
    gt.write_text(json.dumps(ground_truth()))
    lm.write_text("".join(json.dumps(r) + "\n" for r in landmarks()))
    return gt, lm


def _run(*argv: str) -> tuple:
    r = subprocess.run([sys.executable, "-c", PEAK, *argv], capture_output=True, text=True, timeout=300)
    lines = [ln for ln in r.stderr.splitlines() if not ln.startswith("PEAK_KB")]
    peak = [int(ln.split()[1]) for ln in r.stderr.splitlines() if ln.startswith("PEAK_KB")]
    return r.returncode, lines, peak[0] if peak else None


def test_map_eval_refuses_a_report_without_newlines_in_bounded_memory(tmp_path):
    gt, lm = _files(tmp_path)
    ok = tmp_path / "ok.report.jsonl"
    ok.write_text(json.dumps({"record": "header", "k": 3, "n": 5}) + "\n")
    rc, _, base = _run("map", "eval", str(lm), "--ground-truth", str(gt), "--report", str(ok))
    assert rc == 0 and base
    huge = tmp_path / "huge.report.jsonl"  # 512 MB of NUL bytes, no newline (sparse: no disk used)
    with huge.open("wb") as fh:
        fh.write(json.dumps({"record": "header"}).encode() + b"\n")
        fh.truncate(512 << 20)
    rc, lines, peak = _run("map", "eval", str(lm), "--ground-truth", str(gt), "--report", str(huge))
    assert rc == 1 and len(lines) == 1, lines
    assert f"{huge}:2: line longer than 1 MB" in lines[0] and "Traceback" not in lines[0]
    assert peak - base < 64 * 1024, (base, peak)  # kB: the file was not read into memory (~1 GB as text)


def test_report_and_export_lines_over_the_cap_and_huge_files_are_refused(tmp_path):
    rep = tmp_path / "r.report.jsonl"
    head, tail = '{"record": "header", "pad": "', '"}\n'
    rep.write_text(head + "x" * (MAX_RECORD_BYTES - len(head) - len(tail)) + tail)  # the cap, newline included
    assert rep.stat().st_size == MAX_RECORD_BYTES and read_report(rep)[0]["record"] == "header"
    rep.write_text(head + "x" * (MAX_RECORD_BYTES + 1 - len(head) - len(tail)) + tail)
    with pytest.raises(ValueError, match="r.report.jsonl:1: line longer than 1 MB"):
        read_report(rep)
    big = tmp_path / "big.report.jsonl"
    with big.open("wb") as fh:
        fh.truncate(jsonl.MAX_FILE_BYTES + 1)
    with pytest.raises(ValueError, match="larger than 4096 MB, not read"):
        read_report(big)
    with pytest.raises(ValueError, match="x.jsonl:3: line longer than 100 bytes"):
        list(jsonl.json_lines(_lines(tmp_path / "x.jsonl", ["{}", "", "[" + "1," * 60 + "1]"]), 100))
    assert list(jsonl.json_lines(_lines(tmp_path / "y.jsonl", ["{}", " ", "[1]"]), 100)) == [(1, {}), (3, [1])]
    with pytest.raises(ValueError, match="z.jsonl:2: not JSON"):
        list(jsonl.json_lines(_lines(tmp_path / "z.jsonl", ["{}", "\xff{"]), 100))


def _lines(p, lines):
    p.write_bytes(("\n".join(lines) + "\n").encode("latin-1"))
    return p

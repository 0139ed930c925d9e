"""``objcd fleet`` end to end on a small street with three drives (real bags, the shipped model, external
ground-truth boxes): the store after the fleet equals `objcd map update` on the same drives in the same
order, serially and on a real local Ray (num_cpus=2); the same list again changes nothing; a corrupt
bag and a missing one are reported with path and reason while the others land; a worker killed
mid-drive is retried by Ray and nothing is applied twice; two concurrent fleet writers on PostgreSQL
both land."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from objcd_ros.data.synth_bag import BagConfig, write_demo_bags

from pg_server import pg_server  # noqa: F401
from test_mapping_backends import _content

EXT_MAP = ["--set", "detection_source=external", "--detections-topic", "/map/camera/detections"]
EXT_DRIVE = ["--set", "detection_source=external", "--detections-topic", "/camera/detections"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def _cli(*argv: str, timeout: int = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "objcd_ros.cli", *argv], capture_output=True, text=True,
                          timeout=timeout, env=ENV)


def _export(spec: str) -> list:
    r = _cli("map", "export", spec, "--format", "jsonl")
    assert r.returncode == 0, r.stderr
    return [json.loads(x) for x in r.stdout.splitlines()]


def _ray() -> bool:
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


needs_ray = pytest.mark.skipif(not _ray(), reason="ray is not installed (requirements.txt pins it)")


@pytest.fixture(scope="module")
def street(tmp_path_factory):
    """A survey, three drives of the same street, the map built, and `objcd map update` over the drives."""
    out = tmp_path_factory.mktemp("fleet") / "street"
    write_demo_bags(out, BagConfig(width=384, height=192, live_frames=8, seed=7, detections=True, drives=3))
    built = out.parent / "BUILT.db"
    r = _cli("map", "build", str(out / "map"), "-o", str(built), *EXT_MAP, "--no-progress")
    assert r.returncode == 0, r.stderr
    ref = out.parent / "REF.db"
    shutil.copy(built, ref)
    drives = [str(out / f"drive_{k}") for k in (1, 2, 3)]
    r = _cli("map", "update", str(ref), *drives, *EXT_DRIVE, "--no-progress")
    assert r.returncode == 0, r.stderr
    return {"dir": out, "built": built, "drives": drives, "ref": _export(str(ref)),
            "ref_content": _content(str(ref), rtree=False)}


def _fresh(street, tmp_path) -> str:
    db = tmp_path / "MAP.db"
    shutil.copy(street["built"], db)
    return str(db)


def _same_as_update(street, spec: str) -> None:
    assert _export(spec) == street["ref"]
    got = _content(spec, rtree=False)
    for t, rows in street["ref_content"].items():
        if t == "drives":  # the same drives; fleet and update may differ only in nothing we store
            assert [r[:2] + r[3:] for r in got[t]] == [r[:2] + r[3:] for r in rows]
        else:
            assert got[t] == rows, t


def test_serial_fleet_equals_map_update_and_rerun_changes_nothing(street, tmp_path):
    db = _fresh(street, tmp_path)
    r = _cli("fleet", *street["drives"], "--map", db, "--workers", "1", *EXT_DRIVE, "--no-progress")
    assert r.returncode == 0, r.stderr
    assert r.stdout.count(" written ") >= 3 and "written 3" in r.stdout
    _same_as_update(street, db)
    before = _content(db)
    lst = tmp_path / "drives.txt"
    lst.write_text("# the same three drives\n" + "\n".join(street["drives"]) + "\n")
    again = _cli("fleet", str(lst), "--map", db, "--workers", "1", *EXT_DRIVE, "--no-progress")
    assert again.returncode == 0, again.stderr
    assert "skipped 3" in again.stdout and again.stderr.count("already in the map") == 3
    assert _content(db) == before


@needs_ray
def test_ray_fleet_equals_map_update_with_bad_bags_reported(street, tmp_path):
    db = _fresh(street, tmp_path)
    corrupt = tmp_path / "corrupt_bag"
    corrupt.mkdir()
    (corrupt / "corrupt_bag_0.mcap").write_bytes(b"\x89MCAP0\r\n" + os.urandom(4000))
    foreign = tmp_path / "notes"
    foreign.mkdir()
    (foreign / "readme.txt").write_text("not a bag")
    d = street["drives"]
    r = _cli("fleet", d[0], str(corrupt), d[1], str(foreign), str(tmp_path / "missing"), d[2], "--map", db,
             "--workers", "2", *EXT_DRIVE, "--no-progress")
    assert r.returncode == 1, r.stderr
    assert "local Ray, 2 CPUs" in r.stderr
    for bad in (corrupt, foreign, tmp_path / "missing"):
        assert any(str(bad) in ln and "failed" in ln for ln in r.stderr.splitlines()), (bad, r.stderr)
    assert "Traceback" not in r.stderr and "written 3" in r.stdout and "failed 3" in r.stdout
    _same_as_update(street, db)


def _ray_worker_pids() -> list:
    """Processes of this machine running a fleet actor's drive (Ray names them ray::DriveWorker.observe)."""
    pids = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                cmd = (p / "cmdline").read_bytes().decode(errors="replace")
            except OSError:
                continue
            if cmd.startswith("ray::DriveWorker.observe"):
                pids.append(int(p.name))
    return pids


@needs_ray
def test_killed_worker_is_retried_and_nothing_applied_twice(street, tmp_path):
    db = _fresh(street, tmp_path)
    p = subprocess.Popen([sys.executable, "-m", "objcd_ros.cli", "fleet", *street["drives"], "--map", db,
                          "--workers", "2", *EXT_DRIVE, "--no-progress"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=ENV)
    killed = None
    t0 = time.time()
    while killed is None and time.time() - t0 < 240 and p.poll() is None:
        pids = _ray_worker_pids()
        if pids:
            time.sleep(0.2)  # inside the drive (a drive of this street is a few seconds of observe)
            if pids[0] in _ray_worker_pids():
                os.kill(pids[0], signal.SIGKILL)
                killed = pids[0]
        time.sleep(0.1)
    out, err = p.communicate(timeout=600)
    assert killed is not None, "no fleet worker was seen running a drive"
    assert p.returncode == 0, err
    assert "written 3" in out
    _same_as_update(street, db)


def test_two_concurrent_fleet_writers_on_postgresql_both_land(street, tmp_path, pg_server):
    url = pg_server.fresh_db()
    r = _cli("map", "build", str(street["dir"] / "map"), "-o", url, *EXT_MAP, "--no-progress")
    assert r.returncode == 0, r.stderr
    d = street["drives"]
    procs = [subprocess.Popen([sys.executable, "-m", "objcd_ros.cli", "fleet", *ds, "--map", url, "--workers", "1",
                               *EXT_DRIVE, "--no-progress"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, env=ENV) for ds in ([d[0], d[1]], [d[2], d[1]])]
    outs = [p.communicate(timeout=600) for p in procs]
    assert all(p.returncode == 0 for p in procs), [e for _, e in outs]
    from objcd_ros.mapping.store import open_store

    with open_store(url) as st:
        assert st.counts()["drives"] == 4  # the survey and three drives: drive_2 landed once
        assert sum(st.drive_id(__import__("objcd_ros.mapping.seams", fromlist=["x"]).bag_fingerprint(x)) is not None
                   for x in d) == 3

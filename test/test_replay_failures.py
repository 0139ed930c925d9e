"""Issue 17 items 1, 3, 5, 6, 7, 8 through ``objcd replay``: hostile frames counted, a damaged record
length accounted for, a full disk and SIGINT leaving a readable bag, a (partial) report and one line."""
from __future__ import annotations

import json
import os
import re
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from attacks import corrupt_record_length, jpeg_late_sof
from objcd_ros.data.synth_bag import BagConfig, write_demo_bag
from objcd_ros.replay.offline import ReplayOptions, replay

HERE = Path(__file__).parent
ROOT = HERE.parent
CFG = dict(width=192, height=96, keyframe_spacing=3.0, seed=4, detections=True)
EXTERNAL = {"detection_source": "external", "map_detections_topic": "/map/camera/detections", "gamma": 0.0}


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    env.setdefault("OMP_NUM_THREADS", "1")
    return env


@pytest.fixture(scope="module")
def model():
    import torch

    from objcd_ros.pipeline import load_model

    torch.set_num_threads(1)
    m = load_model(warn=lambda s: None).model
    m.cfg.method = m.matcher.method = "enn"
    return m


def _compressed_drive(tmp_path: Path, frames: int, late_sof_at: int, huge_box_at: int) -> Path:
    """A demo drive with JPEG CompressedImages: frame ``late_sof_at`` claims 8000 x 8000 in an SOF after a 64 KiB
    APP1 segment, frame ``huge_box_at`` gets an extra 20000 x 20000 external box."""
    import cv2
    from rosbags.rosbag2 import Reader, Writer

    from objcd_ros.bags.typestore import typestore
    from objcd_ros.data.synth_bag import _plugin

    write_demo_bag(tmp_path / "raw", BagConfig(**CFG, live_frames=frames))
    ts = typestore()
    C = ts.types["sensor_msgs/msg/CompressedImage"]
    D = "vision_msgs/msg/Detection2DArray"
    with Reader(tmp_path / "raw") as r, Writer(tmp_path / "drive", version=9, storage_plugin=_plugin("mcap")) as w:
        conns, n_img, n_det = {}, 0, 0
        for c in r.connections:
            compressed = c.topic == "/camera/image_raw"
            conns[c.id] = w.add_connection(c.topic + "/compressed" if compressed else c.topic,
                                           C.__msgtype__ if compressed else c.msgtype, typestore=ts)
        for c, t, raw in r.messages():
            if c.topic == "/camera/image_raw":
                m = ts.deserialize_cdr(raw, c.msgtype)
                img = np.asarray(m.data, np.uint8).reshape(m.height, m.width, 3)
                data = jpeg_late_sof(8000, 8000) if n_img == late_sof_at else cv2.imencode(".jpg", img)[1].tobytes()
                raw = ts.serialize_cdr(C(header=m.header, format="jpeg", data=np.frombuffer(data, np.uint8)),
                                       C.__msgtype__)
                n_img += 1
            elif c.msgtype == D and c.topic == "/camera/detections":
                if n_det == huge_box_at:
                    m = ts.deserialize_cdr(raw, D)
                    d = m.detections[0]
                    big = type(d)(header=d.header, results=d.results, bbox=type(d.bbox)(
                        center=type(d.bbox.center)(position=type(d.bbox.center.position)(x=100.0, y=50.0),
                                                   theta=0.0), size_x=20000.0, size_y=20000.0), id="huge")
                    m.detections = list(m.detections) + [big]
                    raw = ts.serialize_cdr(m, D)
                n_det += 1
            w.write(conns[c.id], t, raw)
    return tmp_path / "drive"


def _diagnostics(bag: Path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    (f,) = bag.glob("*.mcap")
    with open(f, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        return [d for _s, c, _m, d in reader.iter_decoded_messages(topics=["/diagnostics"])]


def test_hostile_frames_in_replay_are_counted(model, tmp_path):
    drive = _compressed_drive(tmp_path, 5, late_sof_at=1, huge_box_at=3)
    summ = replay(ReplayOptions(drive=str(drive), out=str(tmp_path / "o"), model=model,
                                detections_topic="/camera/detections",
                                overrides={**EXTERNAL, "input_transport": "compressed"}), progress=False)
    assert summ.accounted and summ.frames_read == 5
    assert dict(summ.skipped) == {"image_too_large": 1} and summ.processed == 4
    assert summ.detections_clipped >= 1 and "clipped to the image: " in summ.format()
    (d,) = _diagnostics(tmp_path / "o")
    kv = {v.key: v.value for v in d.status[0].values}
    assert kv["reason"] == "image_too_large" and "8000x8000" in d.status[0].message


def test_a_corrupted_record_length_in_the_drive_is_a_counted_bad_chunk(model, tmp_path):
    write_demo_bag(tmp_path / "drive", BagConfig(**CFG, live_frames=8))
    from mcap.reader import make_reader

    (f,) = (tmp_path / "drive").glob("*.mcap")
    with open(f, "rb") as fh:
        msgs = [(c.topic, m.log_time) for _s, c, m in make_reader(fh).iter_messages(log_time_order=False)]
    images = [i for i, (t, _ns) in enumerate(msgs) if t == "/camera/image_raw"]
    corrupt_record_length(f, images[3], 11)
    summ = replay(ReplayOptions(drive=str(tmp_path / "drive"), out=str(tmp_path / "o"), model=model,
                                detections_topic="/camera/detections", overrides=dict(EXTERNAL)), progress=False)
    n_images = len(images)
    assert summ.frames_read == n_images and summ.accounted, summ.format()
    assert summ.skipped["bad_chunk"] == 1 and any("damaged record" in p for p in summ.problems)
    assert sum(1 for d in _diagnostics(tmp_path / "o") if "bad_chunk" in d.status[0].message) == 1


# ---------------------------------------------------------------- item 7: disk full
def _replay_cmd(drive: Path, out: Path, *extra: str) -> list:
    return [sys.executable, "-m", "objcd_ros.cli", "replay", str(drive), "-o", str(out), "--detections-topic",
            "/camera/detections", "--set", "detection_source=external", "map_detections_topic=/map/camera/detections",
            "gamma=0.0", *extra]


def _limit_file_size(limit: int):
    def apply():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # write() then fails with EFBIG, as on a full disk
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return apply


@pytest.fixture(scope="module")
def long_drive(tmp_path_factory):
    d = tmp_path_factory.mktemp("long") / "drive"
    write_demo_bag(d, BagConfig(**CFG, live_frames=24))
    return d


@pytest.fixture
def tmpfs(tmp_path):
    """A 1.5 MiB tmpfs (root only; skipped where it cannot be mounted)."""
    where = tmp_path / "tmpfs"
    where.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1536k", "tmpfs", str(where)],
                                           capture_output=True).returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    yield where
    subprocess.run(["umount", str(where)], capture_output=True)


def _check_disk_full_run(out: subprocess.CompletedProcess, bag: Path) -> None:
    import yaml
    from mcap.reader import make_reader
    from rosbags.rosbag2 import Reader

    assert out.returncode == 1, out.stderr
    assert "Traceback" not in out.stderr, out.stderr
    errors = [ln for ln in out.stderr.splitlines() if "error" in ln]
    assert len(errors) == 1 and str(bag) in errors[0] and "summary and metadata.yaml written" in errors[0], out.stderr
    (f,) = bag.glob("*.mcap")
    with open(f, "rb") as fh:
        r = make_reader(fh)
        assert r.get_summary() is not None
        n = sum(1 for _ in r.iter_messages())
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["message_count"] == n > 0
    with Reader(bag) as rr:
        assert sum(1 for _ in rr.messages()) == n
    report = Path(str(bag) + ".report.jsonl")
    head = json.loads(report.read_text().splitlines()[0])
    assert head.get("partial") is True and "writing failed" in head["partial_why"]
    assert "frames read" in out.stdout


def test_disk_full_by_file_size_limit_leaves_a_readable_bag_and_a_report(long_drive, tmp_path):
    out = subprocess.run(_replay_cmd(long_drive, tmp_path / "o", "--no-progress"), env=_env(), capture_output=True,
                         text=True, timeout=600, preexec_fn=_limit_file_size(1_500_000))
    _check_disk_full_run(out, tmp_path / "o")


def test_disk_full_on_a_tiny_tmpfs_leaves_a_readable_bag_and_a_report(long_drive, tmpfs):
    out = subprocess.run(_replay_cmd(long_drive, tmpfs / "o", "--no-progress"), env=_env(), capture_output=True,
                         text=True, timeout=600)
    _check_disk_full_run(out, tmpfs / "o")


def test_disk_full_with_sqlite3_output_is_one_line_and_no_traceback(long_drive, tmp_path):
    out = subprocess.run(_replay_cmd(long_drive, tmp_path / "o", "--no-progress", "--storage", "sqlite3"),
                         env=_env(), capture_output=True, text=True, timeout=600,
                         preexec_fn=_limit_file_size(1_000_000))
    assert out.returncode == 1 and "Traceback" not in out.stderr, out.stderr
    errors = [ln for ln in out.stderr.splitlines() if "error" in ln]
    assert len(errors) == 1 and str(tmp_path / "o") in errors[0], out.stderr


# ---------------------------------------------------------------- item 8: SIGINT
def test_sigint_writes_the_partial_report_and_the_summary_and_exits_130(long_drive, tmp_path):
    from mcap.reader import make_reader

    err = tmp_path / "stderr.txt"
    with open(err, "w") as fh:
        p = subprocess.Popen(_replay_cmd(long_drive, tmp_path / "o"), env=_env(), stdout=subprocess.PIPE,
                             stderr=fh, text=True)
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and p.poll() is None:  # until a few frames are done (the progress bar)
            done = [int(x) for x in re.findall(r"replay:\s+\d+%\|[^|]*\|\s*(\d+)/", err.read_text())]
            if done and max(done) >= 3:
                break
            time.sleep(0.2)
        assert p.poll() is None, err.read_text()
        p.send_signal(signal.SIGINT)
        stdout, _ = p.communicate(timeout=120)
    assert p.returncode == 130, err.read_text()
    assert "Traceback" not in err.read_text()
    assert "interrupted" in stdout and "frames read" in stdout
    m = re.search(r"frames read (\d+)", stdout)
    assert m and 3 <= int(m.group(1)) < 24
    head = json.loads(Path(str(tmp_path / "o") + ".report.jsonl").read_text().splitlines()[0])
    assert head["partial"] is True and head["partial_why"] == "interrupted"
    (f,) = (tmp_path / "o").glob("*.mcap")
    with open(f, "rb") as fh:
        r = make_reader(fh)
        assert r.get_summary() is not None and sum(1 for _ in r.iter_messages()) > 0


# ---------------------------------------------------------------- item 3 through the command
def test_replay_of_a_chunk_bomb_counts_a_bad_chunk_and_exits_1(tmp_path):
    from attacks import zstd_chunk_bomb

    write_demo_bag(tmp_path / "map", BagConfig(**CFG, live_frames=2))
    bomb = zstd_chunk_bomb(tmp_path / "bomb.mcap")
    out = subprocess.run([sys.executable, "-m", "objcd_ros.cli", "replay", str(bomb), "--map", str(tmp_path / "map"),
                          "-o", str(tmp_path / "o"), "--no-progress", "--max-chunk-bytes", str(100 << 20),
                          "--summary-json", str(tmp_path / "s.json")], env=_env(), capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 1 and "Traceback" not in out.stderr, out.stderr
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["frames_read"] == 1 and s["skipped"] == {"bad_chunk": 1} and s["processed"] == 0
    assert any("more than max_chunk_bytes 104857600" in p for p in s["problems"])
    (d,) = _diagnostics(tmp_path / "o")
    assert "bad_chunk" in d.status[0].message and str(bomb) in d.status[0].message

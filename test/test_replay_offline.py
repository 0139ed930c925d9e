"""objcd replay: synthetic map + drive bags through ChangePipeline into an MCAP bag, read back with the
independent mcap reader; nothing lost with bad frames mixed in; determinism; damaged input."""
from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from objcd_ros.data.synth_bag import BagConfig, write_demo_bags
from objcd_ros.replay.offline import OUTPUT_TOPICS, ReplayOptions, replay

CFG = dict(width=192, height=96, live_frames=8, keyframe_spacing=3.0, seed=4, detections=True, bad_frames=True)
# the model's own change threshold (since issue 16 a calibrated change probability, 0.5); the
# distance threshold 0.05 pinned before would now flag every matched pair (p >= 0.11 at d = 0)
EXTERNAL = {"detection_source": "external", "map_detections_topic": "/map/camera/detections", "gamma": 0.0,
            "method": "enn"}


@pytest.fixture(scope="module")
def model():
    import torch

    from objcd_ros.pipeline import load_model

    torch.set_num_threads(1)
    return load_model(warn=lambda s: None).model


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    out = tmp_path_factory.mktemp("replay") / "demo"
    info = write_demo_bags(out, BagConfig(**CFG))
    return out, info, json.loads(Path(info["sidecar"]).read_text())


def _run(bags, model, out, method="enn", **kw):
    d, _, _ = bags
    opts = ReplayOptions(drive=str(d / "drive"), map=str(d / "map"), out=str(out), model=model,
                         detections_topic="/camera/detections", overrides=dict(EXTERNAL, method=method), vote_k=2,
                         vote_n=3, **kw)
    return replay(opts, progress=False)


def decode(bag: Path):
    """[(topic, log_time, decoded)] of every message, decoded by mcap + mcap-ros2-support."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    (f,) = list(Path(bag).glob("*.mcap"))
    with open(f, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        assert reader.get_summary() is not None  # closed properly: summary and footer written
        return [(c.topic, m.log_time, d) for _, c, m, d in reader.iter_decoded_messages()]


def _ns(h):
    return h.stamp.sec * 10**9 + h.stamp.nanosec


@pytest.fixture(scope="module")
def run(bags, model, tmp_path_factory):
    out = tmp_path_factory.mktemp("out") / "o"
    summ = _run(bags, model, out)
    return out, summ, decode(out)


def test_every_message_decodes_with_real_types_and_input_stamps(bags, run):
    _, info, gt = bags
    out, summ, msgs = run
    (f,) = list(out.glob("*.mcap"))
    from mcap.reader import make_reader

    with open(f, "rb") as fh:
        schemas = {c.topic: s.name for s, c, _ in make_reader(fh).iter_messages()}
    assert {t: OUTPUT_TOPICS[t] for t in schemas} == schemas
    assert {"/detections", "/keyframe_detections", "/changes", "/change_mask", "/keyframe_change_mask",
            "/debug_image", "/label_info", "/diagnostics"} == set(schemas)
    good = [fr["stamp_ns"] for fr in gt["frames"]]
    per_topic = Counter(t for t, _, _ in msgs)
    for t in ("/detections", "/keyframe_detections", "/changes", "/change_mask", "/keyframe_change_mask",
              "/debug_image"):
        stamps = [_ns(d.header) for tt, _, d in msgs if tt == t]
        assert stamps == good and [lt for tt, lt, _ in msgs if tt == t] == good  # header stamp = bag time
    for t, _, d in msgs:
        if t in ("/change_mask", "/keyframe_change_mask"):
            assert (d.encoding, d.width, d.height) == ("mono8", 192, 96) and len(d.data) == 192 * 96
        if t == "/debug_image":
            assert d.encoding == "rgb8" and d.height >= 96 and d.width >= 2 * 192
        if t == "/changes":  # no NaN anywhere, statuses from the revised message
            assert all(np.isfinite(c.change_distance) and np.isfinite(c.match_confidence) for c in d.changes)
            assert {c.status for c in d.changes} <= {1, 2, 3, 4, 5}
    assert per_topic["/label_info"] == 1 and summ.processed == len(good)


def test_nothing_lost_with_bad_frames(bags, run):
    _, _, gt = bags
    out, summ, msgs = run
    assert summ.frames_read == len(gt["frames"]) + len(gt["bad_frames"]) == summ.processed + sum(summ.skipped.values())
    assert summ.accounted
    expect = {"unknown_encoding": "bad_image", "truncated_data": "bad_image", "no_keyframe": "no_keyframe_near"}
    skips = {_ns(d.header): dict((kv.key, kv.value) for kv in d.status[0].values)["reason"]
             for t, _, d in msgs if t == "/diagnostics"}
    assert skips == {b["stamp_ns"]: expect[b["kind"]] for b in gt["bad_frames"]}
    assert summ.skipped == Counter(skips.values())
    changes = {_ns(d.header) for t, _, d in msgs if t == "/changes"}
    # every input frame is either an output or a counted skip, never both
    assert changes | set(skips) == {f["stamp_ns"] for f in gt["frames"]} | set(skips) and not changes & set(skips)


def test_detections_and_matches_agree_with_the_ground_truth(bags, run):
    _, _, gt = bags
    out, summ, msgs = run
    frames = {f["stamp_ns"]: f for f in gt["frames"]}
    keys = {k["stamp_ns"]: k for k in gt["keyframes"]}
    same_key, ok, tot = 0, 0, 0
    dets = {_ns(d.header): d for t, _, d in msgs if t == "/detections"}
    for t, _, d in msgs:
        if t != "/changes":
            continue
        f = frames[_ns(d.header)]
        kns = _ns(d.keyframe_header)
        same_key += kns == f["keyframe_stamp_ns"]
        live = [o for o in f["objects"] if o["box_live"]]
        # the external (ground-truth) boxes come out as the node's detections, in order, with their classes
        got = [(x.bbox.center.position.x - x.bbox.size_x / 2, x.bbox.center.position.y - x.bbox.size_y / 2,
                x.bbox.center.position.x + x.bbox.size_x / 2, x.bbox.center.position.y + x.bbox.size_y / 2)
               for x in dets[_ns(d.header)].detections]
        np.testing.assert_allclose(got, [o["box_live"] for o in live], atol=0.51)
        assert [x.results[0].hypothesis.class_id for x in dets[_ns(d.header)].detections] == \
            [o["category_live"] for o in live]
        kids = [o["id"] for o in keys[kns]["objects"]]
        for c in d.changes:
            if c.live_index < 0:
                assert c.map_object_id.startswith(d.map_keyframe_id + "/") and c.status in (4, 5)
                continue
            tot += 1
            truth = live[c.live_index]["id"] if live[c.live_index]["id"] in kids else None
            ok += (kids[c.keyframe_index] if c.keyframe_index >= 0 else None) == truth
    assert same_key >= 0.75 * summ.processed  # association by pose picks the sidecar's nearest keyframe
    # ENN (epipolar-weighted nearest neighbour) with F from the poses: the geometry alone gets most
    # live objects right even with the untrained stand-in model (about 0.67 measured; floor 0.5)
    assert tot > 30 and ok / tot >= 0.5


def test_deterministic(bags, model, run, tmp_path):
    out, _, msgs = run
    _run(bags, model, tmp_path / "again")
    again = decode(tmp_path / "again")
    assert len(again) == len(msgs)
    for (t1, l1, d1), (t2, l2, d2) in zip(msgs, again):
        assert (t1, l1) == (t2, l2)
        assert repr(d1) == repr(d2)


def test_report_written_and_voted(bags, run):
    _, _, gt = bags
    out, summ, _ = run
    from objcd_ros.report.changes import build_report, evaluate, frames_from_bag, read_report

    header, recs = read_report(summ.report)
    # against the sidecar (enn + ground-truth boxes, 2-of-3 voting): measured precision 0.83, recall 0.80
    # (0.45 / 0.83 before the shipped model's affinity_mu 0.3 of 2026-12-25)
    ev = evaluate(recs, gt)
    assert ev["true_changes"] >= 3 and ev["recall"] >= 0.5 and ev["precision"] >= 0.6
    # voting removes one-frame alarms: fewer confirmed changes than frame-by-frame decisions
    # (measured 14 one-frame vs 12 voted with the shipped model; 29 vs 19 before affinity_mu, whose
    # sharper epipolar term leaves fewer one-frame mismatches to remove; 2x with the untrained stand-in)
    frames, _ = frames_from_bag(out)
    assert evaluate(build_report(frames, 1, 1), gt)["predicted_changes"] > ev["predicted_changes"]
    assert header["k"] == 2 and header["output_bag"] == str(out.resolve()) and Path(header["ground_truth"]).is_file()
    assert recs and all(r["observations"] >= r["agreements"] for r in recs)
    assert {r["record"] for r in recs} <= {"map_object", "new_object"}
    assert sum(len(r["frames"]) for r in recs) == sum(summ.statuses.values())


def test_truncated_drive_gives_clear_error_and_valid_bag(bags, tmp_path):
    import shutil

    d, info, _ = bags
    bad = tmp_path / "drive"
    shutil.copytree(d / "drive", bad)
    (f,) = list(bad.glob("*.mcap"))
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    out = tmp_path / "o"
    r = subprocess.run([sys.executable, "-m", "objcd_ros.cli", "replay", str(bad), "--map", str(d / "map"),
                        "-o", str(out), "--detections-topic", "/camera/detections", "--no-progress", "--set",
                        *[f"{k}={v}" for k, v in EXTERNAL.items()], "--summary-json", str(tmp_path / "s.json")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 1 and "Traceback" not in r.stderr
    err = [line for line in r.stderr.splitlines() if "error" in line]
    assert len(err) == 1 and str(f) in err[0] and "damaged bag" in err[0]
    s = json.loads((tmp_path / "s.json").read_text())
    assert 0 < s["frames_read"] < 11 and s["frames_read"] == s["processed"] + sum(s["skipped"].values())
    msgs = decode(out)
    assert len([1 for t, _, _ in msgs if t == "/changes"]) == s["processed"]


def test_single_bag_and_sqlite(model, tmp_path):
    from objcd_ros.data.synth_bag import write_demo_bag

    info = write_demo_bag(tmp_path / "one", BagConfig(**{**CFG, "storage": "sqlite3", "bad_frames": False,
                                                         "live_frames": 3}))
    summ = replay(ReplayOptions(drive=str(tmp_path / "one"), out=str(tmp_path / "o"), model=model,
                                detections_topic="/camera/detections", overrides=dict(EXTERNAL)), progress=False)
    assert list(tmp_path.glob("one/*.db3")) and summ.keyframes == info["keyframes"] >= 2
    assert (summ.frames_read, summ.processed) == (3, 3)  # keyframes from the same bag (no --map)
    with pytest.raises(ValueError, match="exists already"):
        replay(ReplayOptions(drive=str(tmp_path / "one"), out=str(tmp_path / "o"), model=model), progress=False)


def test_keyframes_beyond_capacity_are_counted_as_evicted(model, tmp_path):
    from objcd_ros.data.synth_bag import write_demo_bag

    info = write_demo_bag(tmp_path / "one", BagConfig(**{**CFG, "bad_frames": False, "live_frames": 2}))
    assert info["keyframes"] >= 3
    said = []
    summ = replay(ReplayOptions(drive=str(tmp_path / "one"), out=str(tmp_path / "o"), model=model,
                                detections_topic="/camera/detections",
                                overrides={**EXTERNAL, "keyframe_capacity": 2}), progress=False, log=said.append)
    assert summ.keyframes == info["keyframes"] and summ.keyframes_evicted == info["keyframes"] - 2
    assert summ.as_dict()["keyframes_evicted"] == info["keyframes"] - 2
    assert f"evicted {info['keyframes'] - 2} " in summ.format()
    assert len([s for s in said if "keyframe_capacity 2 reached" in s]) == 1  # warned once


def test_compressed_frame_claiming_a_huge_size_is_a_counted_image_too_large(model, tmp_path):
    """A PNG CompressedImage whose header claims 100000 x 100000 pixels is one image_too_large skip;
    the frames after it are still processed (frames read = processed + skipped)."""
    from rosbags.rosbag2 import Reader, Writer

    from objcd_ros.bags.typestore import typestore
    from objcd_ros.data.synth_bag import _plugin, write_demo_bag
    from test_ros_convert import huge_png

    write_demo_bag(tmp_path / "raw", BagConfig(**{**CFG, "bad_frames": False, "live_frames": 3}))
    ts = typestore()
    C = ts.types["sensor_msgs/msg/CompressedImage"]
    ctype = C.__msgtype__
    with Reader(tmp_path / "raw") as r, Writer(tmp_path / "drive", version=9, storage_plugin=_plugin("mcap")) as w:
        conns = {}
        lives = []
        for c in r.connections:
            topic, typ = ((c.topic + "/compressed", ctype) if c.topic == "/camera/image_raw"
                          else (c.topic, c.msgtype))
            conns[c.id] = w.add_connection(topic, typ, typestore=ts)
        for c, t, raw in r.messages():
            if c.topic != "/camera/image_raw":
                w.write(conns[c.id], t, raw)
                continue
            m = ts.deserialize_cdr(raw, c.msgtype)
            img = np.asarray(m.data, np.uint8).reshape(m.height, m.width, 3)
            import cv2

            lives.append(t)
            data = huge_png() if len(lives) == 2 else cv2.imencode(".png", img)[1].tobytes()
            w.write(conns[c.id], t, ts.serialize_cdr(C(header=m.header, format="bgr8; png compressed bgr8",
                                                        data=np.frombuffer(data, np.uint8)), ctype))
    summ = replay(ReplayOptions(drive=str(tmp_path / "drive"), out=str(tmp_path / "o"), model=model,
                                detections_topic="/camera/detections",
                                overrides={**EXTERNAL, "input_transport": "compressed",
                                           "map_image_topic": "/map/camera/image_raw"}), progress=False)
    assert summ.frames_read == 3 and summ.processed == 2 and dict(summ.skipped) == {"image_too_large": 1}


def test_cli_report_from_a_bag(bags, run, tmp_path, capsys):
    """`objcd report OUT_BAG` builds the same report from the recorded /changes as replay did."""
    import shutil

    from objcd_ros.cli import main
    from objcd_ros.report.changes import read_report

    d, info, _ = bags
    out, summ, _ = run
    bag = tmp_path / "o"
    shutil.copytree(out, bag)
    assert main(["report", str(bag), "--vote", "2/3", "--drive", str(d / "drive"), "--map", str(d / "map"),
                 "--ground-truth", info["sidecar"], "--sheets", str(tmp_path / "s")]) == 0
    text = capsys.readouterr().out
    assert "against the ground truth: precision" in text
    _, a = read_report(tmp_path / "o.report.jsonl")
    _, b = read_report(summ.report)
    assert a == b

"""``objcd replay --encode-ahead N``: live frames read, decoded and encoded on a second thread give the
serial replay's output bag, report and counts exactly (the model's detector and external boxes, bad frames
mixed in, an interruption); the worker hands a reader's exception over at its place and never outlives the
replay; the pipeline counts an encoding made ahead only when it uses it."""
from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
import pytest

from objcd_ros.data.synth_bag import BagConfig, write_demo_bags
from objcd_ros.replay.ahead import frames_ahead
from objcd_ros.replay.offline import ReplayOptions, replay
from test_replay_offline import model  # noqa: F401 - the shipped model on one torch thread (fixture)

CFG = dict(width=192, height=96, live_frames=10, keyframe_spacing=3.0, seed=5, detections=True, bad_frames=True)
EXTERNAL = {"detection_source": "external", "map_detections_topic": "/map/camera/detections"}


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    out = tmp_path_factory.mktemp("ahead") / "demo"
    write_demo_bags(out, BagConfig(**CFG))
    return out


def _run(bags, model, out, overrides, dets="", **kw):
    opts = ReplayOptions(drive=str(bags / "drive"), map=str(bags / "map"), out=str(out), model=model,
                         detections_topic=dets, overrides=overrides, **kw)
    return replay(opts, progress=False)


def _messages(bag: Path):
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as r:
        return [(c.topic, t, bytes(raw)) for c, t, raw in r.messages()]


def _report(path: str):
    lines = Path(path).read_text().splitlines()
    header = json.loads(lines[0])
    header.pop("output_bag")  # the two runs write to two folders
    return header, lines[1:]


def _same(a, b, out_a, out_b):
    assert _messages(out_a) == _messages(out_b)  # every message, byte for byte
    assert _report(a.report) == _report(b.report)
    da, db = a.as_dict(), b.as_dict()
    for k in ("frames_read", "processed", "skipped", "keyframes", "statuses", "f_sources", "messages_written",
              "problems", "notes", "detections_clipped", "partial"):
        assert da[k] == db[k], k


@pytest.mark.parametrize("kind,worker", [("model detector", "process"), ("model detector", "thread"),
                                         ("external boxes", "process")])
def test_encode_ahead_gives_the_serial_output(bags, model, tmp_path, kind, worker):
    over, dets = ({}, "") if kind == "model detector" else (EXTERNAL, "/camera/detections")
    serial = _run(bags, model, tmp_path / "serial", over, dets)
    ahead = _run(bags, model, tmp_path / "ahead", over, dets, encode_ahead=2, encode_worker=worker)
    assert serial.processed >= 5 and sum(serial.skipped.values()) >= 1  # bad frames among them
    assert sum(serial.statuses.values()) > 0
    _same(serial, ahead, tmp_path / "serial", tmp_path / "ahead")
    assert not [t for t in threading.enumerate() if t.name == "objcd-replay-ahead"]


def test_interrupted_replay_with_encode_ahead_stops_where_the_serial_one_does(bags, model, tmp_path):
    def stop_after(n):
        seen = [0]

        def should_stop():
            seen[0] += 1
            return seen[0] > n
        return should_stop

    # (asked once per keyframe loaded, then once per live frame)
    serial = _run(bags, model, tmp_path / "serial", EXTERNAL, "/camera/detections", should_stop=stop_after(9))
    ahead = _run(bags, model, tmp_path / "ahead", EXTERNAL, "/camera/detections", should_stop=stop_after(9),
                 encode_ahead=3)
    assert serial.stopped and ahead.stopped and 3 <= serial.frames_read == ahead.frames_read < CFG["live_frames"]
    _same(serial, ahead, tmp_path / "serial", tmp_path / "ahead")
    assert not [t for t in threading.enumerate() if t.name == "objcd-replay-ahead"]


class _Encoder:
    def submit(self, fr):
        return _Value(f"enc{fr}")


class _Value:
    def __init__(self, v):
        self.v = v

    def result(self):
        return self.v


def test_frames_ahead_raises_the_readers_error_at_its_place_and_bounds_the_read_ahead():
    def items():
        for i in range(3):
            yield i, i, None
        yield 3, ("skip", "detail"), None
        raise OSError("the bag broke")

    got = []
    with pytest.raises(OSError, match="the bag broke"):
        for item in frames_ahead(items(), _Encoder(), 2):
            got.append(item)
    assert got == [(0, 0, None, "enc0"), (1, 1, None, "enc1"), (2, 2, None, "enc2"), (3, ("skip", "detail"), None, None)]

    read = []

    def endless():
        i = 0
        while True:
            read.append(i)
            yield i, i, None
            i += 1

    gen = frames_ahead(endless(), _Encoder(), 2)
    assert next(gen)[0] == 0
    import time

    time.sleep(0.3)  # the worker runs ahead, at most the queue's 2 items beyond the one it holds
    assert len(read) <= 5
    gen.close()
    assert not [t for t in threading.enumerate() if t.name == "objcd-replay-ahead"]


def test_encode_ahead_in_a_process_with_two_torch_threads_gives_the_serial_output(bags, model, tmp_path):
    """The parent's torch on two threads: its OpenMP pool does not survive the fork, so the encoder process
    runs on one thread (without that its first parallel op waited for ever). Its encodings are then those
    of one thread, not the parent's two: the same frames, skips and counts, floats that may differ in the
    last bits (byte for byte only with torch on one thread, as the tests above)."""
    import torch

    saved = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        serial = _run(bags, model, tmp_path / "serial", {})
        got = {}
        t = threading.Thread(target=lambda: got.setdefault("r", _run(bags, model, tmp_path / "ahead", {},
                                                                     encode_ahead=2, encode_worker="process")),
                             daemon=True)
        t.start()
        t.join(300)
        assert not t.is_alive(), "the replay with a forked encoder did not finish (torch threads 2)"
    finally:
        torch.set_num_threads(saved)
    da, db = serial.as_dict(), got["r"].as_dict()
    for k in ("frames_read", "processed", "skipped", "keyframes", "f_sources", "problems", "partial"):
        assert da[k] == db[k], k
    assert [t for t, _s, _r in _messages(tmp_path / "serial")] == [t for t, _s, _r in _messages(tmp_path / "ahead")]


def test_encode_ahead_out_of_range_is_a_clear_error(bags, model, tmp_path):
    with pytest.raises(ValueError, match="encode_ahead must be 0..16"):
        _run(bags, model, tmp_path / "o", {}, encode_ahead=100)
    with pytest.raises(ValueError, match="encode_worker must be one of"):
        _run(bags, model, tmp_path / "o2", {}, encode_ahead=1, encode_worker="gpu")
    with pytest.raises(ValueError, match="--encode-worker process needs device cpu"):
        _run(bags, model, tmp_path / "o3", {"device": "cuda"}, encode_ahead=1, encode_worker="process")
    assert not (tmp_path / "o3").exists()  # refused before anything is written


def test_pipeline_counts_an_encoding_made_ahead_only_when_it_uses_it(model):
    from objcd_ros.data.camera import camera_pose, intrinsics
    from objcd_ros.pipeline import ChangePipeline, ExternalDetections, Frame, PipelineConfig
    from objcd_ros.pipeline.class_map import ClassMap

    K = intrinsics(192, 96, 90.0)
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (96, 192, 3), dtype=np.uint8)
    # one box cut by the border (clipped), one of a class id the class map lacks (unmapped, kept)
    dets = ExternalDetections(np.array([[-5, 10, 30, 40], [50, 20, 80, 60]], np.float32), ["1", "99"],
                              np.ones(2, np.float32))

    def pipe():
        p = ChangePipeline(model, PipelineConfig(detection_source="external",
                                                 class_map=ClassMap({"1": "traffic_sign"}, "keep")))
        p.add_keyframe(Frame(1, "map", img, K, camera_pose(0, 0, 1.5), dets))
        return p

    def counts(p):
        return p.clipped_detections, p.unknown_class_detections, p.config.class_map.unmapped_total

    a, b = pipe(), pipe()
    base = counts(a)
    assert counts(b) == base
    live = Frame(2, "cam", img, K, camera_pose(0.5, 0, 1.5), dets)
    ra = a.process(live)
    enc = b.encode_ahead(live)
    assert counts(b) == base  # made, not yet counted
    rb = b.process(live, enc)
    assert counts(a) == counts(b) and counts(a) != base
    assert [c.status for c in ra.change.changes] == [c.status for c in rb.change.changes]
    assert np.array_equal(ra.change.live_mask, rb.change.live_mask)
    # settings changed after the encoding was made: process encodes again, counts once
    enc = b.encode_ahead(live)
    b.set_thresholds(max_objects=1)
    a.set_thresholds(max_objects=1)
    ra, rb = a.process(live), b.process(live, enc)
    assert counts(a) == counts(b)
    assert len(ra.change.live.boxes) == len(rb.change.live.boxes) == 1
    # a frame without a keyframe near it is not encoded ahead
    assert b.encode_ahead(Frame(3, "cam", img, K, camera_pose(500, 0, 1.5), dets)) is None
    a.close()
    b.close()


class _Unpicklable(ValueError):
    def __init__(self, text):
        super().__init__(text)
        self.hook = lambda: None  # a lambda does not pickle


class _TwoArgs(RuntimeError):
    def __init__(self, a, b):  # pickles, but does not unpickle (args is one tuple)
        super().__init__(f"{a}: {b}")


def test_an_encoder_error_that_pickles_but_does_not_unpickle_comes_back_as_its_kind():
    import pickle

    import objcd_ros.replay.ahead as ahead
    from objcd_ros.pipeline.core import LiveEncoding

    class FakePipe:
        def encode_ahead(self, frame):
            return LiveEncoding(frame, 0, None, error=_TwoArgs("model", "bad"))

    saved, ahead._CHILD_PIPE = ahead._CHILD_PIPE, FakePipe()
    try:
        enc = pickle.loads(ahead._encode_in_child("frame"))
    finally:
        ahead._CHILD_PIPE = saved
    assert type(enc.error) is RuntimeError and str(enc.error) == "_TwoArgs: model: bad"


def test_an_encoder_error_that_does_not_pickle_keeps_its_kind_and_text():
    import pickle

    import objcd_ros.replay.ahead as ahead
    from objcd_ros.pipeline.core import LiveEncoding

    class FakePipe:
        def encode_ahead(self, frame):
            return LiveEncoding(frame, 0, None, error=_Unpicklable("bad boxes"))

    saved, ahead._CHILD_PIPE = ahead._CHILD_PIPE, FakePipe()
    try:
        enc = pickle.loads(ahead._encode_in_child("frame"))
    finally:
        ahead._CHILD_PIPE = saved
    assert enc.frame is None and type(enc.error) is ValueError and str(enc.error) == "_Unpicklable: bad boxes"

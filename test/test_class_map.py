"""class_map (their class ids -> our categories) and the debug view of `objcd detect-changes --debug`."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from objcd_ros.cli import main
from objcd_ros.pipeline.class_map import parse_class_map
from objcd_ros.pipeline.frame import ExternalDetections

ROOT = Path(__file__).resolve().parents[1]
YOLO = ROOT / "config" / "class_map_yolo_coco.yaml"


def _dets(names):
    n = len(names)
    return ExternalDetections(np.tile([[0, 0, 10, 10]], (n, 1)).astype(np.float32) + np.arange(n)[:, None],
                              names, np.linspace(0.9, 0.5, n))


def test_class_map_forms_unmapped_counts_and_errors(tmp_path):
    from objcd_ros.data import CATEGORIES
    from objcd_ros.pipeline import params

    cm = parse_class_map(str(YOLO))
    assert cm.check_targets(list(CATEGORIES)) is None  # every target is one of our categories
    out = cm.apply(_dets(["2", "car", "4", "0", "stop sign", "4", "dog"]))
    assert out.class_names == ["car", "car", "pedestrian", "traffic_sign"]
    assert out.boxes[:, 0].tolist() == [0, 1, 3, 4] and out.scores[0] == pytest.approx(0.9)
    assert dict(cm.unmapped_counts) == {"4": 2, "dog": 1} and cm.unmapped_total == 3
    inline = parse_class_map("2=car, 9=traffic_light")
    assert inline.apply(_dets(["9", "2", "1"])).class_names == ["traffic_light", "car"]
    assert "not among the model's classes" in parse_class_map("1=bicycle").check_targets(list(CATEGORIES))
    keep = tmp_path / "keep.json"
    keep.write_text('{"class_map": {"0": "pedestrian"}, "unmapped": "keep"}')
    assert parse_class_map(str(keep)).apply(_dets(["0", "5"])).class_names == ["pedestrian", "5"]
    assert parse_class_map("") is None
    bad = tmp_path / "bad.yaml"
    bad.write_text("class_map: [1, 2")
    for text, msg in (("2:car", "is not ID=name"), (str(tmp_path / "none.yaml"), "class map file not found"),
                      (str(bad), "not valid YAML"), ("=car", "empty class id")):
        with pytest.raises(ValueError, match=msg):
            parse_class_map(text)
        assert params.validate("class_map", text).startswith("class_map: ")
    assert params.validate("class_map", str(YOLO)) is None
    assert params.pipeline_config({**params.defaults(), "class_map": str(YOLO)}).class_map.mapping["11"] == "traffic_sign"


def test_pipeline_maps_external_classes_before_the_model():
    """ChangePipeline (rclpy-free) with a yolo-style vocabulary: our names in the result, unmapped counted."""
    from objcd_ros.geometry.synthetic import intrinsics, render, street_scene
    from objcd_ros.pipeline import ChangePipeline, Frame, PipelineConfig, load_model

    W, H = 320, 180
    img = render(street_scene(np.random.default_rng(2)), intrinsics(W, H, 70.0), np.eye(4), (W, H))
    boxes = np.array([[20, 40, 80, 150], [110, 30, 160, 120], [200, 60, 260, 170]], np.float32)
    model = load_model(warn=lambda m: None).model
    model.cfg.method, model.cfg.gamma = "nn", 0.0
    pipe = ChangePipeline(model, PipelineConfig(detection_source="external", class_map=parse_class_map(str(YOLO)),
                                                concurrent_estimation=False))
    kf = Frame(1, "map", img, None, None, ExternalDetections(boxes, ["2", "0", "4"], [0.9, 0.8, 0.7]))
    assert pipe.add_keyframe(kf).ok
    out = pipe.process(Frame(2, "cam", img, None, None, ExternalDetections(boxes, ["car", "0", "4"], [0.9] * 3)))
    assert out.ok, out
    assert [out.change.live.name(i) for i in range(len(out.change.live))] == ["car", "pedestrian"]
    assert [out.change.keyframe.name(i) for i in range(len(out.change.keyframe))] == ["car", "pedestrian"]
    assert pipe.config.class_map.unmapped_total == 2 and pipe.unknown_class_detections == 0
    pipe.close()


def test_detect_changes_debug_writes_the_node_picture(tmp_path, capsys):
    from objcd_ros.geometry.synthetic import intrinsics, pose, render, street_scene

    W, H = 320, 180
    scene = street_scene(np.random.default_rng(4))
    K = intrinsics(W, H, 70.0)
    cv2.imwrite(str(tmp_path / "key.png"), render(scene, K, np.eye(4), (W, H)))
    cv2.imwrite(str(tmp_path / "live.png"), render(scene, K, pose(yaw_deg=3.0, t=(0.4, 0.0, 0.2)), (W, H)))
    w = ROOT / "objcd_ros" / "models" / "default.safetensors"
    args = ["detect-changes", str(tmp_path / "key.png"), str(tmp_path / "live.png"), "--weights", str(w)]  # KEYFRAME LIVE
    assert main(args + ["--debug", str(tmp_path / "nope" / "d.png")]) == 1
    assert "--debug" in capsys.readouterr().err
    assert main(args + ["--debug", str(tmp_path / "debug.png")]) == 0
    capsys.readouterr()
    dbg = cv2.imread(str(tmp_path / "debug.png"))
    assert dbg.shape == (H + 22, 2 * W, 3)
    key, live = cv2.imread(str(tmp_path / "key.png")), cv2.imread(str(tmp_path / "live.png"))
    # keyframe left, live right: equal except where boxes and lines are drawn
    assert np.mean(np.all(dbg[:H, :W] == key, axis=2)) > 0.8 and np.mean(np.all(dbg[:H, W:] == live, axis=2)) > 0.8
    assert dbg[H:].any()  # the legend strip

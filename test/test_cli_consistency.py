"""The objcd command line is consistent: help for everything, one --set and -o/--out style,
the shipped model as default weights, keyframe-first image order, --version, no "Broken pipe";
and `objcd play` says when nobody subscribed and keeps its own command line from rclpy."""
from __future__ import annotations

import argparse
import os
import random
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from objcd_ros import __version__
from objcd_ros.cli import build_parser, config_dir

OBJCD = [sys.executable, "-m", "objcd_ros.cli"]


def _subparsers(parser: argparse.ArgumentParser) -> dict:
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            return dict(a.choices), {c.dest: c.help for c in a._choices_actions}
    return {}, {}


def test_every_subcommand_and_every_option_has_help():
    subs, helps = _subparsers(build_parser())
    assert len(subs) >= 14
    missing = []

    def check(prefix: str, subs: dict, helps: dict) -> None:  # nested groups too (objcd import socd, ...)
        for name, sp in subs.items():
            if not helps.get(name):
                missing.append(f"{prefix}{name}")
            missing.extend(f"{prefix}{name} {a.option_strings or a.dest}" for a in sp._actions
                           if not a.help and a.dest != "help")
            check(f"{prefix}{name} ", *_subparsers(sp))

    check("", subs, helps)
    assert missing == []


@pytest.mark.parametrize("argv,dest", [
    (["replay", "d", "-o", "o"], "set"),
    (["export-model", "ck", "-o", "o"], "set"),
    (["eval", "--data", "d"], "override"),
    (["map", "build", "b", "-o", "o"], "set"),
    (["map", "update", "m", "d"], "set"),
    (["fleet", "d", "--map", "m"], "set"),
])
def test_set_takes_several_values_and_repeats(argv, dest):
    p = build_parser()
    one = vars(p.parse_args(argv + ["--set", "a=1", "b=2"]))[dest]
    rep = vars(p.parse_args(argv + ["--set", "a=1", "--set", "b=2"]))[dest]
    assert one == rep == ["a=1", "b=2"]


@pytest.mark.parametrize("argv", [["synth"], ["synth-bag"], ["train", "--config", "c"], ["eval", "--data", "d"],
                                  ["tune", "--data", "d"], ["export-model", "ck"], ["replay", "d"],
                                  ["record", "--topics", "/t"]])
def test_every_output_is_o_or_out(argv):
    p = build_parser()
    short, long = vars(p.parse_args(argv + ["-o", "X"])), vars(p.parse_args(argv + ["--out", "X"]))
    key = "out_opt" if argv[0] == "record" else "out"
    assert short[key] == long[key] == "X"


def test_version_and_config_dir():
    out = subprocess.run(OBJCD + ["--version"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == f"objcd {__version__}"
    out = subprocess.run(OBJCD + ["--config-dir"], capture_output=True, text=True, timeout=60)
    folder = Path(out.stdout.strip())
    assert out.returncode == 0 and folder == Path(config_dir())
    assert (folder / "fastdds_large_images.xml").is_file() and (folder / "change_node.yaml").is_file()


@pytest.mark.parametrize("cmd", [OBJCD + ["--help"], OBJCD + ["replay", "--help"],
                                 [str(Path(sys.executable).parent / "change_node"), "--help"]])
def test_no_broken_pipe_message_when_the_reader_goes_away(cmd):
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # like `| head -0`: the reader is gone before anything is written
    err = proc.stderr.read().decode()
    rc = proc.wait(timeout=60)
    assert err == "" and rc in (0, 141), (rc, err)


def test_detect_changes_defaults_to_the_shipped_model_keyframe_first(tmp_path):
    from objcd_ros.geometry.synthetic import intrinsics, render, street_scene

    K = intrinsics(256, 128, 70.0)
    img = render(street_scene(np.random.default_rng(3)), K, np.eye(4), (256, 128))
    cv2.imwrite(str(tmp_path / "key.png"), img)
    cv2.imwrite(str(tmp_path / "live.png"), img[:, ::-1])
    env = dict(os.environ, OMP_NUM_THREADS="1")
    out = subprocess.run(OBJCD + ["detect-changes", str(tmp_path / "key.png"), str(tmp_path / "live.png"),
                                  "--live-mask", str(tmp_path / "lm.png")], capture_output=True, text=True,
                         timeout=300, env=env)
    assert out.returncode == 0, out.stderr
    assert '"changes"' in out.stdout and cv2.imread(str(tmp_path / "lm.png")).shape[:2] == (128, 256)
    usage = subprocess.run(OBJCD + ["detect-changes", "--help"], capture_output=True, text=True, timeout=60).stdout
    assert "keyframe live" in " ".join(usage.split())
    for sub in ("eval", "tune"):
        assert build_parser().parse_args([sub, "--data", "d"]).weights is None  # None = the shipped model


@pytest.mark.ros
def test_play_warns_when_nobody_subscribes_and_keeps_its_arguments_from_rclpy(tmp_path):
    from objcd_ros.data.synth_bag import BagConfig, write_demo_bags

    write_demo_bags(tmp_path / "b", BagConfig(width=96, height=48, live_frames=2, keyframe_spacing=3.0, seed=2))
    env = dict(os.environ, ROS_DOMAIN_ID=str(random.randint(201, 230)), RMW_IMPLEMENTATION="rmw_fastrtps_cpp",
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    out = subprocess.run(OBJCD + ["play", str(tmp_path / "b" / "drive"), "--wait", "1", "--hold", "0",
                                  "--remap", "/camera/pose:=/elsewhere/pose"],
                         capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 0, out.stderr
    warn = [ln for ln in out.stderr.splitlines() if "no subscriber on" in ln]
    assert len(warn) == 1 and "/camera/image_raw" in warn[0] and "/elsewhere/pose" in warn[0], out.stderr
    assert "deprecat" not in out.stderr.lower() and "played" in out.stdout

"""Packaging: CLI, entry points, package.xml, ament index, core without rclpy."""
from __future__ import annotations

import os
import subprocess

import pytest
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def test_objcd_help_lists_every_subcommand_and_each_has_its_own_help(capsys):
    """Every ``*commands.py`` module of the package with a ``register`` is in the CLI, the installed
    ``objcd`` lists exactly the parser's subcommands, and each one's --help is its own
    usage line (exit 0); no subcommand or an unknown one is a usage error (exit 2)."""
    import argparse
    import importlib
    import re

    from objcd_ros import cli

    modules = sorted("objcd_ros." + ".".join(p.relative_to(ROOT / "objcd_ros").with_suffix("").parts)
                     for p in (ROOT / "objcd_ros").rglob("*commands.py"))
    unregistered = [m for m in modules if hasattr(importlib.import_module(m), "register")
                    and m not in cli.COMMAND_MODULES]
    assert not unregistered, f"add to objcd_ros.cli.COMMAND_MODULES: {unregistered}"
    action = next(a for a in cli.build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    subs = set(action.choices)
    assert len(subs) >= 14, sorted(subs)
    out = subprocess.run([str(BIN / "objcd"), "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    listed = set(re.findall(r"^    ([a-z][a-z0-9-]*)", out.stdout, re.M))
    assert listed == subs, (sorted(listed ^ subs), out.stdout)
    capsys.readouterr()
    for sub in sorted(subs):
        with pytest.raises(SystemExit) as done:
            cli.main([sub, "--help"])
        assert done.value.code == 0
        text = capsys.readouterr().out
        assert text.startswith(f"usage: objcd {sub} "), text[:200]
        assert len(text.splitlines()) >= 4  # a usage line, a description and options
    assert cli.main([]) == 2 and "usage: objcd" in capsys.readouterr().out
    with pytest.raises(SystemExit) as done:
        cli.main(["no-such-command"])
    assert done.value.code == 2 and "invalid choice: 'no-such-command'" in capsys.readouterr().err


def test_objcd_fundamental_reports_unreadable_file_without_traceback(tmp_path):
    out = subprocess.run([str(BIN / "objcd"), "fundamental", str(tmp_path / "a.png"),
                          str(tmp_path / "b.png")], capture_output=True, text=True, timeout=60)
    assert out.returncode == 1
    assert "no such image file" in out.stderr and "Traceback" not in out.stderr


def test_objcd_fundamental_on_image_files(tmp_path):
    import cv2
    import numpy as np

    from objcd_ros.geometry.synthetic import intrinsics, pose, render, street_scene

    scene = street_scene(np.random.default_rng(0))
    K = intrinsics(640, 480)
    cv2.imwrite(str(tmp_path / "a.png"), render(scene, K, np.eye(4), (640, 480)))
    cv2.imwrite(str(tmp_path / "b.png"), render(scene, K, pose(yaw_deg=8, t=(0.5, 0, 0.3)), (640, 480)))
    out = subprocess.run([str(BIN / "objcd"), "fundamental", str(tmp_path / "a.png"),
                          str(tmp_path / "b.png")], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    import json

    res = json.loads(out.stdout)
    assert res["ok"] and len(res["F"]) == 3 and res["num_inliers"] > 50


@pytest.mark.ros
def test_change_node_entry_point_refuses_a_bad_parameter_in_one_line():
    """The entry point runs the node (full behaviour: test_change_node.py); a refused
    parameter exits 2 before any model is loaded."""
    out = subprocess.run([str(BIN / "change_node"), "--ros-args", "-p", "gamma:=0.5", "-p", "method:=hungarian"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out.stderr
    assert "change_node: method must be one of" in out.stderr and "Traceback" not in out.stderr


def test_package_xml_names_dependencies():
    root = ET.parse(ROOT / "package.xml").getroot()
    assert root.get("format") == "3"
    assert root.findtext("name") == "objcd_ros"
    execs = {e.text for e in root.findall("exec_depend")}
    assert {"rclpy", "sensor_msgs", "geometry_msgs", "vision_msgs", "objcd_msgs"} <= execs
    assert root.find("export/build_type").text == "ament_python"
    assert (ROOT / "resource" / "objcd_ros").exists()


def test_setup_cfg_installs_scripts_for_ros2_run():
    text = (ROOT / "setup.cfg").read_text()
    assert "install_scripts=$base/lib/objcd_ros" in text


@pytest.mark.ros
def test_ament_prefix_path_includes_the_venv():
    assert sys.prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep)
    from ament_index_python.packages import get_package_share_directory

    assert Path(get_package_share_directory("objcd_msgs")).is_dir()


def test_core_imports_no_rclpy():
    code = ("import sys, objcd_ros.geometry, objcd_ros.cli; "
            "import importlib; [importlib.import_module(m) for m in objcd_ros.cli.COMMAND_MODULES]; "
            "bad = [m for m in sys.modules if m.startswith('rclpy')]; print(bad); sys.exit(bool(bad))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr


def test_cli_parser_does_not_load_torch():
    code = ("import sys, objcd_ros.cli as c; c.build_parser(); "
            "bad = [m for m in ('torch', 'torchvision', 'rclpy') if m in sys.modules]; "
            "print(bad); sys.exit(bool(bad))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr

"""The tree builds with colcon the way a ROS 2 Jazzy workspace builds it."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.skipif(shutil.which("colcon", path=str(Path(sys.executable).parent)) is None,
                    reason="colcon is not installed in this environment")
def test_colcon_build_installs_ros2_run_scripts(tmp_path):
    venv_bin = Path(sys.executable).parent
    env = dict(os.environ, PATH=f"{venv_bin}{os.pathsep}{os.environ['PATH']}",
               CMAKE_PREFIX_PATH=sys.prefix)
    cmd = [str(venv_bin / "colcon"), "--log-base", str(tmp_path / "log"), "build",
           "--base-paths", str(ROOT), str(ROOT / "interfaces"),
           "--build-base", str(tmp_path / "build"), "--install-base", str(tmp_path / "install"),
           "--cmake-args", "-DBUILD_TESTING=OFF", f"-DPython3_EXECUTABLE={sys.executable}"]
    out = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert "3 packages finished" in out.stdout
    install = tmp_path / "install"
    node = install / "objcd_ros" / "lib" / "objcd_ros" / "change_node"
    assert node.exists() and (install / "objcd_ros" / "lib" / "objcd_ros" / "objcd").exists()
    assert (install / "objcd_ros" / "share" / "ament_index" / "resource_index" / "packages"
            / "objcd_ros").exists()
    assert (install / "objcd_msgs" / "share" / "objcd_msgs" / "msg" / "ObjectChangeArray.msg").exists()
    assert (install / "objcd_ros" / "share" / "objcd_ros" / "launch" / "change_node.launch.py").exists()
    # the installed script runs the node: a refused parameter exits 2 with one clear line
    run = subprocess.run([str(node), "--ros-args", "-p", "max_objects:=0"], env=env, capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 2 and "max_objects" in run.stderr, run.stderr

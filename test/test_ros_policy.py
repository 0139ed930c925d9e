"""The suite's one policy when rclpy is missing (test/conftest.py): every ROS test is skipped with
the same reason, none errors; OBJCD_REQUIRE_ROS=1 makes it an error. rclpy is made unimportable
for a pytest subprocess by a package of that name, earlier on its path, that raises ImportError."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FILES = ["test/test_change_node.py", "test/test_ros_messages.py", "test/test_ros_convert.py",
         "test/test_node_lifecycle.py"]


def _pytest(tmp_path: Path, **env) -> subprocess.CompletedProcess:
    fake = tmp_path / "shadow" / "rclpy"
    fake.mkdir(parents=True, exist_ok=True)
    (fake / "__init__.py").write_text("raise ImportError('rclpy made unimportable for this test')\n")
    path = os.pathsep.join([str(tmp_path / "shadow"), str(ROOT), os.environ.get("PYTHONPATH", "")])
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rs", *FILES],
                          cwd=ROOT, env=dict(os.environ, PYTHONPATH=path, **env), capture_output=True, text=True,
                          timeout=600)


def test_without_rclpy_every_ros_test_is_skipped_with_one_reason(tmp_path):
    out = _pytest(tmp_path)
    tail = out.stdout.strip().splitlines()[-1]
    assert out.returncode == 0 and "skipped" in tail and "passed" not in tail and "error" not in tail, out.stdout[-3000:]
    skipped = [ln for ln in out.stdout.splitlines() if ln.startswith("SKIPPED")]
    assert skipped and all("ROS 2 test: rclpy cannot be imported" in ln for ln in skipped), skipped


def test_objcd_require_ros_turns_the_skips_into_an_error(tmp_path):
    out = _pytest(tmp_path, OBJCD_REQUIRE_ROS="1")
    assert out.returncode != 0 and "OBJCD_REQUIRE_ROS is set but rclpy cannot be imported" in out.stdout + out.stderr

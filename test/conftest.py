"""The test suite's one policy for the ROS 2 parts.

Tests that need the ROS 2 Python packages (rclpy, the message packages, a change_node
process) are marked ``ros`` (``pytestmark = pytest.mark.ros`` in a module, or on one
test). When rclpy cannot be imported (checked once, in a subprocess, so this process
stays rclpy-free) every ``ros`` test is skipped with the same reason, and the rest of
the suite runs. With ``OBJCD_REQUIRE_ROS=1`` (where ROS must be there) a missing rclpy
is an error instead of skips.
"""
from __future__ import annotations

import os
import subprocess
import sys
from functools import lru_cache
from typing import Optional

import pytest


@lru_cache(maxsize=1)
def ros_missing() -> Optional[str]:
    """None when rclpy imports, else why not (the last line of the error)."""
    out = subprocess.run([sys.executable, "-c", "import rclpy, rclpy.lifecycle"], capture_output=True, text=True)
    if out.returncode == 0:
        return None
    lines = out.stderr.strip().splitlines()
    return lines[-1] if lines else f"exit code {out.returncode}"


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "ros: needs the ROS 2 Python packages (rclpy, message packages); "
                                       "skipped when rclpy is missing (test/conftest.py)")


def pytest_collection_modifyitems(config: pytest.Config, items: list) -> None:
    ros_items = [i for i in items if i.get_closest_marker("ros")]
    if not ros_items:
        return
    why = ros_missing()
    if why is None:
        return
    if os.environ.get("OBJCD_REQUIRE_ROS", "") not in ("", "0"):
        raise pytest.UsageError(f"OBJCD_REQUIRE_ROS is set but rclpy cannot be imported: {why}")
    skip = pytest.mark.skip(reason=f"ROS 2 test: rclpy cannot be imported ({why}); scripts/setup.sh installs it")
    for item in ros_items:
        item.add_marker(skip)

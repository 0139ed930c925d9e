"""scripts/setup.sh on its failure paths, each with a throwaway OBJCD_VENV under tmp.

None of these runs a full set-up: each stops (or is stopped) before pip installs
anything. A full fresh set-up is what CI's scripts/test does first.
"""
from __future__ import annotations

import fcntl
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SETUP = ROOT / "scripts" / "setup.sh"
INPUTS = ["scripts/setup.sh", "requirements.txt", "requirements-ros-wheels.txt", "requirements-nodeps.txt",
          "requirements-test.txt", "constraints-venv.txt", "setup.py", "setup.cfg", "package.xml"]


def _env(venv: Path, **kw) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("OBJCD_")}
    env.update(OBJCD_VENV=str(venv), OBJCD_PYTHON=sys.executable, **kw)
    return env


def _copy_root(dst: Path) -> Path:
    """The set-up's inputs copied to dst (a second checkout, as far as setup.sh can tell)."""
    for rel in INPUTS:
        (dst / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / rel, dst / rel)
    shutil.copytree(ROOT / "interfaces", dst / "interfaces")
    for script in ("scripts/test", "scripts/demo", ".ci/run"):
        (dst / script).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / script, dst / script)
    return dst


def _run_until(cmd, env, log: Path, needle: str, timeout: float) -> str:
    """Run cmd until its output contains needle (or it ends / times out); then stop it; the output."""
    with open(log, "w") as f:
        proc = subprocess.Popen(cmd, env=env, stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline and proc.poll() is None and needle not in log.read_text():
            time.sleep(0.1)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    return log.read_text()


def test_missing_input_file_is_named(tmp_path):
    root = _copy_root(tmp_path / "root")
    (root / "requirements-nodeps.txt").unlink()
    venv = tmp_path / "venv"
    out = subprocess.run(["bash", str(root / "scripts" / "setup.sh")], env=_env(venv),
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 1
    assert "missing" in out.stderr and "requirements-nodeps.txt" in out.stderr, out.stderr
    assert not venv.exists()


@pytest.mark.parametrize("script", ["scripts/setup.sh", "scripts/test", "scripts/demo", ".ci/run"])
def test_started_through_a_symlink_it_uses_the_real_checkout(tmp_path, script):
    root = _copy_root(tmp_path / "root")
    (root / "requirements-test.txt").unlink()  # so set-up stops at the input check and says where it looked
    link_dir = tmp_path / "elsewhere" / "bin"
    link_dir.mkdir(parents=True)
    (link_dir / "linked").symlink_to(root / script)
    out = subprocess.run([str(link_dir / "linked")], env=_env(tmp_path / "venv"),
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 1
    assert f"missing in {root}: requirements-test.txt" in out.stderr, out.stderr


def test_venv_without_pip_is_detected_and_rebuilt(tmp_path):
    venv = tmp_path / "venv"
    # the state an interrupted `python -m venv` leaves: an interpreter, no pip
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    assert subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "--version"],
                          capture_output=True).returncode != 0
    log = _run_until([str(SETUP)], _env(venv), tmp_path / "log", "installing pinned Python packages", 300)
    assert "is broken" in log and "recreating it" in log, log
    assert "No module named pip" not in log
    assert "installing pinned Python packages" in log, log  # it got past the venv with pip working
    assert subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "--version"],
                          capture_output=True).returncode == 0


@pytest.mark.skipif(shutil.which("flock") is None, reason="flock (util-linux) is not installed")
def test_a_second_run_waits_for_the_lock(tmp_path):
    venv = tmp_path / "venv"
    lock = Path(f"{venv}.setup.lock")
    with open(lock, "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX)  # as a first set-up of the same venv would
        log = _run_until([str(SETUP)], _env(venv), tmp_path / "log", "waiting", 60)
    assert "another set-up" in log and "waiting" in log, log
    assert not venv.exists()  # it did not touch the venv while the other run held it


def _sourced(script: str, env: dict) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", "-c", f"source {SETUP}; {script}"], env=env, capture_output=True,
                          text=True, timeout=120)


def test_interrupted_interface_install_is_rebuilt_not_taken_for_upstream(tmp_path):
    """A cmake install that dies after writing files leaves the package marked incomplete."""
    venv = tmp_path / "venv"
    prefix = venv
    fake_bin = tmp_path / "bin"
    fake_bin.mkdir()
    # cmake that configures and builds, but is killed in the middle of installing
    (fake_bin / "cmake").write_text(
        "#!/bin/bash\n"
        "if [[ \"$1\" == --install ]]; then\n"
        f"  mkdir -p {prefix}/share/vision_msgs {prefix}/pkg/vision_msgs/msg\n"
        f"  touch {prefix}/pkg/vision_msgs/__init__.py {prefix}/pkg/vision_msgs/msg/__init__.py\n"
        "  kill -9 $$\n"
        "fi\nexit 0\n")
    (fake_bin / "cmake").chmod(0o755)
    env = _env(venv, PATH=f"{fake_bin}{os.pathsep}{os.environ['PATH']}",
               PYTHONPATH=str(prefix / "pkg"))
    common = f"PREFIX={prefix}; PY={sys.executable}; "
    out = _sourced(common + "build_interface vision_msgs", env)
    assert out.returncode != 0
    marker = prefix / "share" / "vision_msgs" / ".built-by-objcd_ros"
    assert marker.read_text().strip() == "incomplete"
    # the partial install imports, yet it is ours and gets rebuilt
    out = _sourced(common + "if is_upstream_interface vision_msgs; then echo upstream; else echo ours; fi", env)
    assert out.stdout.strip() == "ours", out.stdout + out.stderr
    # and a complete build writes the source hash atomically
    (fake_bin / "cmake").write_text("#!/bin/bash\nexit 0\n")
    out = _sourced(common + "build_interface vision_msgs && interface_source_hash vision_msgs", env)
    assert out.returncode == 0, out.stderr
    assert marker.read_text().strip() == out.stdout.strip().splitlines()[-1]
    assert not Path(f"{marker}.tmp").exists()

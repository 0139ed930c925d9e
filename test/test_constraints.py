"""The pinned requirements with each constraints file: the project venv, and a venv beside apt ROS 2 Jazzy.

constraints-jazzy.txt is for Ubuntu 24.04 (Python 3.12), so its check evaluates
every pinned package's own requirements for Python 3.12 on x86_64 Linux: the
metadata of the installed copy where the venv has that version, else of that
release's wheel (pip download --no-deps: numpy and OpenCV, about 70 MB, cached by
pip; skipped when the index is unreachable). The full pip resolution,
torch's CUDA wheels included (about 1 GB of downloads), runs with
OBJCD_NETWORK_TESTS=1.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import urllib.request
from importlib import metadata
from pathlib import Path

import pytest
from packaging.markers import default_environment
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[1]
UBUNTU_2404 = dict(default_environment(), python_version="3.12", python_full_version="3.12.3",
                   sys_platform="linux", platform_system="Linux", platform_machine="x86_64",
                   implementation_name="cpython", platform_python_implementation="CPython")


def _reqs(name: str) -> list[Requirement]:
    out = []
    for line in (ROOT / name).read_text().splitlines():
        line = line.split("#")[0].strip()
        if line and not line.startswith("-"):
            out.append(Requirement(line))
    return out


def _exact(reqs: list[Requirement]) -> dict[str, str]:
    pins = {}
    for r in reqs:
        specs = list(r.specifier)
        if len(specs) == 1 and specs[0].operator == "==":
            pins[canonicalize_name(r.name)] = specs[0].version
    return pins


def _installed(name: str):
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def test_project_venv_has_exactly_the_pinned_versions():
    pins = _exact(_reqs("requirements.txt") + _reqs("requirements-test.txt") + _reqs("constraints-venv.txt"))
    assert {"numpy", "opencv-python-headless", "torch", "torchvision"} <= set(pins)
    wrong = {n: (v, _installed(n)) for n, v in pins.items() if _installed(n) != v}
    assert not wrong, f"pinned vs installed: {wrong}"
    for r in _reqs("requirements.txt"):  # the ranges admit the venv's versions
        assert r.specifier.contains(_installed(r.name), prereleases=True), r


PLATFORMS = ["manylinux2014_x86_64"] + [f"manylinux_2_{i}_x86_64" for i in range(17, 40)]


def _pip_target_args() -> list[str]:
    args = ["--only-binary=:all:", "--python-version", "3.12"]
    for p in PLATFORMS:
        args += ["--platform", p]
    return args


def _requires_dist(name: str, version: str, tmp: Path) -> list[str]:
    """Requires-Dist of name==version: the installed copy, else its Python 3.12 wheel (pip download)."""
    if _installed(name) == version:
        return metadata.requires(name) or []
    dest = tmp / name
    out = subprocess.run([sys.executable, "-m", "pip", "download", "--no-deps", "--disable-pip-version-check",
                          *_pip_target_args(), "-d", str(dest), f"{name}=={version}"],
                         capture_output=True, text=True, timeout=600)
    if out.returncode != 0:
        pytest.skip(f"cannot download {name}=={version} (network?): {out.stderr.strip().splitlines()[-1:]}")
    (wheel,) = dest.glob("*.whl")
    dist = next(iter(metadata.distributions(path=[str(wheel)])))
    return dist.requires or []


def test_jazzy_constraints_agree_with_every_pinned_package(tmp_path):
    reqs = _reqs("requirements.txt") + _reqs("requirements-test.txt")
    jazzy = _exact(_reqs("constraints-jazzy.txt"))
    assert jazzy["numpy"].startswith("1.26.")  # Ubuntu 24.04's python3-numpy (the ABI of apt ROS)
    pins = {**_exact(reqs), **jazzy}
    assert pins["torch"] == "2.14.1" and pins["torchvision"] == "0.29.1"
    for r in reqs:  # the ranges in requirements.txt admit the Jazzy pins
        name = canonicalize_name(r.name)
        assert r.specifier.contains(pins[name], prereleases=True), (r, pins[name])
    conflicts = []
    for name, version in sorted(pins.items()):
        for line in _requires_dist(name, version, tmp_path):
            dep = Requirement(line)
            dname = canonicalize_name(dep.name)
            if dname not in pins or (dep.marker and not dep.marker.evaluate(dict(UBUNTU_2404, extra=""))):
                continue
            if not dep.specifier.contains(pins[dname], prereleases=True):
                conflicts.append(f"{name} {version} requires {dep}, pinned {dname}=={pins[dname]}")
    assert not conflicts, conflicts


@pytest.mark.skipif(os.environ.get("OBJCD_NETWORK_TESTS") != "1",
                    reason="full pip resolution downloads ~1 GB of wheels; set OBJCD_NETWORK_TESTS=1")
def test_jazzy_constraints_resolve_with_pip_for_python_3_12(tmp_path):
    cmd = [sys.executable, "-m", "pip", "install", "--dry-run", "--ignore-installed", *_pip_target_args(),
           "--target", str(tmp_path / "t"), "--report", str(tmp_path / "r.json"),
           "-r", str(ROOT / "requirements.txt"), "-r", str(ROOT / "requirements-test.txt"),
           "-c", str(ROOT / "constraints-jazzy.txt")]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=1200)
    assert out.returncode == 0, out.stderr[-3000:]
    got = {canonicalize_name(i["metadata"]["name"]): i["metadata"]["version"]
           for i in json.loads((tmp_path / "r.json").read_text())["install"]}
    assert got["numpy"] == "1.26.4" and got["torch"] == "2.14.1" and got["torchvision"] == "0.29.1"
    assert got["opencv-python-headless"].startswith("4.")

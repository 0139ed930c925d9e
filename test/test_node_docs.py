"""What a new user meets: docs/node.md in step with the code, the launch file and parameter file
against the node's declared parameters, the node's default topics meeting `objcd synth-bag` /
`objcd play` without remaps, and ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST honoured by the node."""
from __future__ import annotations

import ast
import os
import random
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from objcd_ros.pipeline import params as P
from objcd_ros.pipeline.params_doc import markdown_table
from objcd_ros.ros.topics import topic_table_md

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def _section(text: str, name: str) -> str:
    start = text.index(f"<!-- {name}:begin")
    start = text.index("-->", start) + 3
    return text[start:text.index(f"<!-- {name}:end -->")].strip()


def test_docs_node_tables_are_the_code_s():
    doc = (ROOT / "docs" / "node.md").read_text()
    assert _section(doc, "params") == markdown_table()
    assert _section(doc, "topics") == topic_table_md()
    assert "docs/node.md" in (ROOT / "README.md").read_text()


def _launch_calls() -> dict:
    tree = ast.parse((ROOT / "launch" / "change_node.launch.py").read_text())
    calls = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
            kw = {k.arg: k.value for k in node.keywords}
            calls.setdefault(node.func.id, []).append((node, kw))
    return calls


def test_launch_file_names_the_installed_node_and_its_parameter_file():
    """No `launch` here: the file is parsed (ast), and what it names is checked against
    setup.py, the node and config/change_node.yaml. Not checked: that `ros2 launch` runs it."""
    calls = _launch_calls()
    (node, kw), = calls["LifecycleNode"]
    const = {k: v.value for k, v in kw.items() if isinstance(v, ast.Constant)}
    assert const == {"package": "objcd_ros", "executable": "change_node", "name": "change_node",
                     "output": "screen"}
    setup = (ROOT / "setup.py").read_text()
    assert '"change_node = objcd_ros.ros.change_node:main"' in setup  # the executable it starts
    assert 'f"share/{PACKAGE}/config", files("config/*.yaml")' in setup  # where the default file is installed
    from objcd_ros.ros.change_node import NODE_NAME

    assert const["name"] == NODE_NAME
    declared = {c.args[0].value for c, _ in calls["DeclareLaunchArgument"]}
    used = {c.args[0].value for c, _ in calls["LaunchConfiguration"]}
    assert used <= declared and used == {"params_file", "namespace"}
    joins = [n for n in ast.walk(ast.parse((ROOT / "launch" / "change_node.launch.py").read_text()))
             if isinstance(n, ast.Call) and getattr(n.func, "attr", "") == "join"]
    assert any([a.value for a in j.args if isinstance(a, ast.Constant)] == ["config", "change_node.yaml"]
               for j in joins)  # the default parameter file: <share>/objcd_ros/config/change_node.yaml
    data = yaml.safe_load((ROOT / "config" / "change_node.yaml").read_text())
    assert list(data) == [NODE_NAME] and set(data[NODE_NAME]["ros__parameters"]) == set(P.PARAMS)
    assert P.load_yaml(ROOT / "config" / "change_node.yaml") == P.defaults()  # every value valid: the defaults


def _env(**kw) -> dict:
    return dict(os.environ, ROS_DOMAIN_ID=str(random.randint(120, 200)), RMW_IMPLEMENTATION="rmw_fastrtps_cpp",
                ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", OMP_NUM_THREADS="1", **kw)


@pytest.mark.ros
def test_the_node_declares_exactly_the_parameters_of_the_file(tmp_path):
    import rclpy
    from rcl_interfaces.srv import ListParameters

    env = _env()
    log = open(tmp_path / "n.log", "w")
    proc = subprocess.Popen([str(BIN / "change_node"), "--ros-args", "-r", "__ns:=/docs", "--params-file",
                             str(ROOT / "config" / "change_node.yaml"), "-p", "autostart:=false"],
                            env=env, stdout=log, stderr=subprocess.STDOUT)
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(env["ROS_DOMAIN_ID"]))
    try:
        node = rclpy.create_node("docs_peer", context=ctx)
        cli = node.create_client(ListParameters, "/docs/change_node/list_parameters")
        assert cli.wait_for_service(timeout_sec=90), (tmp_path / "n.log").read_text()
        ex = rclpy.executors.SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        # ask again while there is no answer: a node still starting answers late, and a request sent
        # before the DDS reply channel has matched gets a reply nobody receives (seen once in CI)
        t0 = time.monotonic()
        fut = cli.call_async(ListParameters.Request())
        while not fut.done() and time.monotonic() - t0 < 150:
            ex.spin_until_future_complete(fut, timeout_sec=10)
            if not fut.done():
                cli.remove_pending_request(fut)
                fut = cli.call_async(ListParameters.Request())
        assert fut.done(), "list_parameters got no answer in 150 s:\n" + (tmp_path / "n.log").read_text()
        names = set(fut.result().result.names) - {"use_sim_time", "start_type_description_service"}
        assert names == set(P.PARAMS)
    finally:
        rclpy.try_shutdown(context=ctx)
        proc.terminate()
        assert proc.wait(timeout=30) == 0
        log.close()


def _udp_ports(pid: int) -> set:
    out = subprocess.run(["ss", "-uanp"], capture_output=True, text=True).stdout
    return {int(line.split()[3].rsplit(":", 1)[1]) for line in out.splitlines() if f"pid={pid}," in line}


@pytest.mark.ros
@pytest.mark.skipif(shutil.which("ss") is None, reason="ss (iproute2) is not installed")
def test_localhost_discovery_range_is_honoured_by_the_node(tmp_path):
    """Fast DDS listens for discovery multicast on 7400 + 250 * domain; with
    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST the node's process does not (loopback unicast only),
    a SUBNET node (the control) does."""
    domain = random.randint(120, 200)
    ports = {}
    for rng in ("LOCALHOST", "SUBNET"):
        env = dict(_env(), ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE=rng)
        proc = subprocess.Popen([str(BIN / "change_node"), "--ros-args", "-r", f"__ns:=/{rng.lower()}",
                                 "-p", "autostart:=false"], env=env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        try:
            end = time.monotonic() + 60
            while time.monotonic() < end and len(_udp_ports(proc.pid)) < 3:
                time.sleep(0.5)
            time.sleep(1.0)
            ports[rng] = _udp_ports(proc.pid)
        finally:
            proc.terminate()
            assert proc.wait(timeout=30) == 0
    multicast = 7400 + 250 * domain
    assert ports["LOCALHOST"] and multicast not in ports["LOCALHOST"], ports
    assert multicast in ports["SUBNET"], ports


@pytest.mark.ros
def test_default_topics_meet_synth_bag_and_play_without_remaps(tmp_path):
    """`objcd synth-bag`, `change_node -p map_bag:=...` and `objcd play` with no remap at all."""
    env = _env()
    objcd = [sys.executable, "-m", "objcd_ros.cli"]
    out = subprocess.run(objcd + ["synth-bag", "-o", str(tmp_path / "bags"), "--size", "192x96",
                                  "--live-frames", "6", "--seed", "1"], capture_output=True, text=True, env=env,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    log = open(tmp_path / "n.log", "w")
    node = subprocess.Popen([str(BIN / "change_node"), "--ros-args", "-p", f"map_bag:={tmp_path / 'bags' / 'map'}",
                             "-p", "threads:=1", "-p", "input_reliability:=reliable", "-p", "input_depth:=20",
                             "-p", "queue_size:=10"], env=env, stdout=log,
                            stderr=subprocess.STDOUT)
    try:
        end = time.monotonic() + 180
        while time.monotonic() < end and "keyframes loaded" not in (tmp_path / "n.log").read_text():
            time.sleep(0.5)
        play = subprocess.run(objcd + ["play", str(tmp_path / "bags" / "drive"), "--wait", "30", "--rate", "0.5",
                                       "--hold", "2"], capture_output=True, text=True, env=env, timeout=300)
        assert play.returncode == 0 and "no subscriber" not in play.stderr, play.stderr
        time.sleep(3)
    finally:
        node.terminate()
        assert node.wait(timeout=60) == 0
        log.close()
    text = (tmp_path / "n.log").read_text()
    totals = text.rsplit("frames in total: ", 1)[-1].splitlines()[0]
    n_in, n_out = int(totals.split("in ")[1].split(",")[0]), int(totals.split("out ")[1].split(",")[0])
    assert n_in == 6 and n_out >= 1, text[-2000:]

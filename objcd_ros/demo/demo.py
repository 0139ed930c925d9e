"""The main job (``scripts/demo``): change_node live over the demo drive, recorded, reported.

1. builds the demo map and drive bags if missing (``objcd_ros.demo.bags``);
2. starts ``change_node`` as its own process with config/change_node.yaml, the default
   model and the map bag; an ``objcd record`` process records its outputs to MCAP;
3. plays the drive bag into it with ``objcd play`` (waiting until the node subscribes);
4. builds the change report from the recorded ``/changes`` (temporal voting), prints
   the summary and the confirmed changes against the ground truth (precision and
   recall), writes contact sheets, and says where everything is.
While no trained model is shipped, the node runs the seeded untrained stand-in, whose
own detections mean nothing; the demo then feeds it the bag's ground-truth boxes as
external detections (change_node's bring-your-own-detector input) and says so.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Optional

ROOT = Path(__file__).resolve().parents[2]
RECORD_TOPICS = ["/detections", "/keyframe_detections", "/changes", "/change_mask", "/keyframe_change_mask",
                 "/label_info", "/diagnostics"]


def _say(text: str) -> None:
    print(f"[demo {time.strftime('%H:%M:%S')}] {text}", flush=True)


def _tool(name: str, module: str) -> list[str]:
    exe = Path(sys.executable).with_name(name)
    return [str(exe)] if exe.exists() else [sys.executable, "-m", module]


def _trained_model_shipped() -> bool:
    from .. import model as M

    load_default = getattr(M, "load_default", None)
    if load_default is None:
        return False
    try:
        return load_default() is not None
    except FileNotFoundError:
        return False


def _stop(proc: Optional[subprocess.Popen], name: str, timeout: float = 20.0) -> None:
    if proc is None or proc.poll() is not None:
        return
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        _say(f"{name} did not stop on SIGINT; terminating it")
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


def _last_diagnostics(bag: Path) -> dict:
    from ..bags.reader import BagReader

    last = {}
    with BagReader(bag, ["/diagnostics"]) as r:
        for m in r.messages():
            msg = r.deserialize(m)
            for st in msg.status:
                if "change detection" in st.name:
                    last = {kv.key: kv.value for kv in st.values}
    return last


def main(argv: Optional[list[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="scripts/demo", description=__doc__.splitlines()[0])
    ap.add_argument("--dir", default=os.environ.get("OBJCD_DEMO_DIR", str(ROOT / "demo_out")),
                    help="demo folder: bags/ (built once) and run/ (each run's outputs); default ./demo_out")
    ap.add_argument("--rate", type=float, default=0.3,
                    help="play the drive at RATE x its recorded 10 Hz (default 0.3: the node keeps up on 2 cores)")
    ap.add_argument("--detections", choices=("auto", "model", "external"), default="auto",
                    help="model: the node's own detector; external: the bag's ground-truth boxes; auto: model "
                         "when a trained model is shipped, else external")
    ap.add_argument("--vote", default="3/5", metavar="K/N", help="confirm a change when K of the last N agree")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads of the node (default 1: faster than 2 on a busy 2-core machine)")
    ap.add_argument("--node-arg", action="append", default=[], metavar="ARG",
                    help="extra change_node --ros-args argument, e.g. --node-arg=-p --node-arg=gamma:=0.4")
    a = ap.parse_args(argv)
    t_start = time.monotonic()
    from .bags import ensure_demo_bags

    base = Path(a.dir)
    _say(f"demo bags in {base / 'bags'} (built if missing)")
    bags = ensure_demo_bags(base / "bags")
    run = base / "run"
    if run.exists():
        shutil.rmtree(run)
    run.mkdir(parents=True)
    source = a.detections
    trained = _trained_model_shipped()
    if source == "auto":
        source = "model" if trained else "external"
    extra = []
    if trained and source == "model":
        _say("the shipped model's detector is below the paper's (class-agnostic AP50 about 0.6 on the "
             "held-out town, docs/results.md), so expect missed and spurious objects; `scripts/demo "
             "--detections external` feeds the bag's ground-truth boxes instead and shows the matching and "
             "change network on their own")
    if not trained:
        _say("no trained model is shipped yet: change_node runs the seeded UNTRAINED stand-in"
             + (", so the demo gives it the bag's ground-truth boxes as external detections (change_node's "
                "bring-your-own-detector input)" if source == "external" else "; its own detections mean nothing")
             + "; matching uses method enn (epipolar-weighted nearest neighbour: with F from the poses the "
               "geometry carries the matching while the learned parts are untrained)")
        extra = ["-p", "method:=enn"]
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE=os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST"),
               RMW_IMPLEMENTATION=os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp"),
               ROS_DOMAIN_ID=os.environ.get("ROS_DOMAIN_ID", str(random.randint(1, 100))))
    profile = ROOT / "config" / "fastdds_large_images.xml"
    if (env["RMW_IMPLEMENTATION"] == "rmw_fastrtps_cpp" and profile.is_file()
            and not env.get("FASTDDS_DEFAULT_PROFILES_FILE") and not env.get("FASTRTPS_DEFAULT_PROFILES_FILE")):
        # the default shared-memory segment (~0.5 MB) is smaller than one 640x360 image: without this,
        # images go over UDP and best-effort subscribers (the node's default) lose most of them
        env["FASTDDS_DEFAULT_PROFILES_FILE"] = env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(profile)
        _say(f"Fast DDS profile {profile} (16 MB shared-memory segments for camera images)")
    node_cmd = _tool("change_node", "objcd_ros.ros.change_node") + [
        "--ros-args", "--params-file", str(ROOT / "config" / "change_node.yaml"),
        "-p", f"map_bag:={bags['map']}", "-p", f"threads:={a.threads}",
        "-r", "image:=/camera/image_raw", "-r", "camera_info:=/camera/camera_info", "-r", "pose:=/camera/pose",
        *extra, *a.node_arg]
    if source == "external":
        node_cmd += ["-p", "detection_source:=external", "-p", "map_detections_topic:=/map/camera/detections",
                     "-r", "external_detections:=/camera/detections"]
    objcd = _tool("objcd", "objcd_ros.cli")
    out_bag = run / "changes_bag"
    node = rec = None
    node_log = open(run / "change_node.log", "w")
    try:
        subscribed = run / ".recorder_subscribed"
        rec = subprocess.Popen(objcd + ["record", str(out_bag), "--topics", *RECORD_TOPICS, "--idle", "5",
                                        "--idle-topics", "/changes", "--duration", "300",
                                        "--subscribed-file", str(subscribed)],
                               env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        _say(f"starting change_node (log: {run / 'change_node.log'})")
        node = subprocess.Popen(node_cmd, env=env, stdout=node_log, stderr=subprocess.STDOUT)
        end = time.monotonic() + 120  # the recorder must hear every output before the first frame goes in
        while not subscribed.exists() and time.monotonic() < end and node.poll() is None and rec.poll() is None:
            time.sleep(0.1)
        subscribed.unlink(missing_ok=True)
        topics = ["/camera/image_raw", "/camera/camera_info", "/camera/pose"] + (
            ["/camera/detections"] if source == "external" else [])
        _say(f"playing {bags['drive']} at {a.rate:g}x (waiting for change_node to subscribe first)")
        play = subprocess.run(objcd + ["play", str(bags["drive"]), "--rate", str(a.rate), "--wait", "120",
                                       "--topics", *topics], env=env, capture_output=True, text=True)
        if node.poll() is not None:
            _say(f"change_node exited with {node.returncode}; see {run / 'change_node.log'}")
            return 1
        if play.returncode != 0:
            _say(f"objcd play failed: {play.stderr.strip()}")
            return 1
        _say(play.stdout.strip())
        _say("waiting for the last outputs (the recorder stops 5 s after the last /changes)")
        try:
            rout, _ = rec.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            _stop(rec, "objcd record")
            rout, _ = rec.communicate()
        _say(rout.strip().splitlines()[-1] if rout.strip() else "recorder stopped")
    finally:
        _stop(rec, "objcd record")
        _stop(node, "change_node")
        node_log.close()
    if not out_bag.exists():
        _say("nothing was recorded")
        return 1
    return _report(a, bags, out_bag, run, source, t_start)


def _report(a, bags, out_bag: Path, run: Path, source: str, t_start: float) -> int:
    from ..report.changes import ReportBuilder, evaluate, frames_from_bag, write_report
    from ..report.sheets import format_summary, write_contact_sheets

    k, n = (int(v) for v in a.vote.split("/"))
    frames, problem = frames_from_bag(out_bag)
    rb = ReportBuilder(k, n)
    for f in frames:
        rb.add(f)
    records = rb.records()
    header = {"frames": len(frames), "k": k, "n": n, "drive_bag": str(bags["drive"].resolve()),
              "map_bag": str(bags["map"].resolve()), "output_bag": str(out_bag.resolve()),
              "ground_truth": str(bags["ground_truth"].resolve()), "detections": source,
              "topics": {"live_image": "/camera/image_raw", "keyframe_image": "/map/camera/image_raw",
                         "change_mask": "/change_mask", "keyframe_change_mask": "/keyframe_change_mask",
                         "changes": "/changes"}}
    report = run / "report.jsonl"
    write_report(report, records, header)
    gt = json.loads(bags["ground_truth"].read_text())
    diag = _last_diagnostics(out_bag)
    n_in = len(gt["frames"]) + len(gt.get("bad_frames", []))
    skipped = {k[len("skipped_"):]: v for k, v in diag.items() if k.startswith("skipped_") and k != "skipped_total"
               and v != "0"}
    print()
    print(f"change_node ({diag.get('model', '?')}, detections: {source}): {n_in} drive frames played at "
          f"{10 * a.rate:g} Hz, {diag.get('frames_in', '?')} received, {len(frames)} processed (changes recorded), "
          f"skipped {diag.get('skipped_total', '?')} {skipped or ''}; latency p50 {diag.get('latency_p50_ms', '?')} "
          f"ms, p95 {diag.get('latency_p95_ms', '?')} ms; keyframes held {diag.get('keyframes_held', '?')}")
    print(format_summary(header, records, evaluate(records, gt)))
    sheets = write_contact_sheets(header, records, run / "sheets")
    print()
    print(f"output bag:     {out_bag}  (MCAP; objcd report {report} re-prints this)")
    print(f"change report:  {report}")
    print(f"contact sheets: {sheets[0] if sheets else '(no confirmed changes)'}"
          + (f" and {len(sheets) - 1} per-change PNGs" if sheets else ""))
    print(f"node log:       {run / 'change_node.log'}")
    print(f"demo time: {time.monotonic() - t_start:.0f} s")
    if problem:
        print(f"warning: {problem}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

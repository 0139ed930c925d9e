"""CLI subcommands of bag replay: play, record, replay, report."""
from __future__ import annotations

import argparse
import sys

from ..cli_options import add_run_options


def register(sub: argparse._SubParsersAction) -> None:
    """Add the replay subcommands."""
    p = sub.add_parser("play", help="publish a rosbag2 bag into ROS 2 (rclpy), at the recorded rate",
                       description="Publish a bag's messages with their real types at the recorded rate "
                                   "(or --rate times it). Topics named *keyframe* (after --remap) are latched "
                                   "(reliable, transient-local), the rest reliable + volatile.")
    p.add_argument("bag", help="bag folder, .mcap or .db3")
    p.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default 1.0)")
    p.add_argument("--clock", action="store_true", help="publish /clock with the bag time")
    p.add_argument("--topics", action="extend", nargs="+", default=None, metavar="TOPIC",
                   help="play only these topics")
    p.add_argument("--remap", action="extend", nargs="+", default=[], metavar="FROM:=TO",
                   help="publish topic FROM as TO")
    p.add_argument("--latch", action="extend", nargs="+", default=[], metavar="TOPIC",
                   help="also latch these topics (transient-local)")
    p.add_argument("--wait", type=float, default=0.0, metavar="SEC",
                   help="wait up to SEC for a subscriber on every topic before starting")
    p.add_argument("--hold", type=float, default=0.5, metavar="SEC",
                   help="keep publishers alive SEC after the last message (default 0.5)")
    p.set_defaults(func=_play)

    p = sub.add_parser("record", help="record ROS 2 topics into a rosbag2 bag (rclpy; MCAP by default)",
                       description="Subscribe to the given topics (each with its publishers' reliability and "
                                   "durability) and write every message, stamped with its receive time. "
                                   "Stops on SIGINT/SIGTERM, --duration or --idle.")
    p.add_argument("out", nargs="?", default=None, help="output bag folder (must not exist); or -o/--out")
    p.add_argument("-o", "--out", dest="out_opt", default=None, metavar="OUT", help="the output bag folder")
    p.add_argument("--topics", action="extend", nargs="+", required=True, metavar="TOPIC", help="topics to record")
    p.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap", help="bag storage (default mcap)")
    p.add_argument("--duration", type=float, default=0.0, help="stop after SEC (default: no limit)")
    p.add_argument("--idle", type=float, default=0.0, help="stop SEC after the last message (default: never)")
    p.add_argument("--idle-topics", action="extend", nargs="+", default=None, metavar="TOPIC",
                   help="only messages on these topics count for --idle (e.g. /changes, not /diagnostics)")
    p.add_argument("--ready-file", default=None, help="write this file once started (for scripts)")
    p.add_argument("--subscribed-file", default=None,
                   help="write this file once every topic is subscribed (for scripts)")
    p.set_defaults(func=_record)

    _register_report(sub)

    p = sub.add_parser("replay", help="run a recorded drive through the change pipeline into an output bag",
                       description="Offline replay: keyframes from --map (or the drive bag), live frames from "
                                   "the drive bag, the same ChangePipeline and message converters as "
                                   "change_node; the node's output topics (with the input stamps) go into "
                                   "OUT_BAG, plus a change report OUT_BAG.report.jsonl.")
    p.add_argument("drive", metavar="DRIVE_BAG", help="drive bag folder, .mcap or .db3")
    p.add_argument("--map", default=None, metavar="MAP_BAG", help="map bag (default: keyframes from DRIVE_BAG)")
    p.add_argument("-o", "--out", required=True, metavar="OUT_BAG", help="output bag folder (must not exist)")
    add_run_options(p, "parameter overrides, e.g. --set detection_source=external gamma=0.3 (or --set repeated)",
                    metavar="NAME=VALUE", progress_help="no progress line")
    p.add_argument("--topics", action="extend", nargs="+", default=None, metavar="TOPIC",
                   help="live topics: IMAGE [CAMERA_INFO [POSE]] ('' or none to go without one; "
                        "default /camera/image_raw /camera/camera_info /camera/pose)")
    p.add_argument("--detections-topic", default="", help="live external detections (detection_source external)")
    p.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap", help="output bag storage (default mcap)")
    p.add_argument("--report", default=None, help="report path (default OUT_BAG.report.jsonl)")
    p.add_argument("--ground-truth", default=None, help="synth-bag ground truth to name in the report header")
    p.add_argument("--vote", default="3/5", metavar="K/N",
                   help="a change is confirmed when K of the last N observations agree (default 3/5)")
    p.add_argument("--max-chunk-bytes", type=int, default=None, metavar="N",
                   help="MCAP chunks / messages larger than N bytes are skipped as bad_chunk, never decompressed "
                        "(default: the max_chunk_bytes parameter, 64 MiB; docs/robustness.md)")
    p.add_argument("--summary-json", default=None, help="also write the summary as JSON here")
    p.add_argument("--encode-ahead", type=int, default=0, metavar="N",
                   help="read, decode and encode up to N live frames ahead on a second thread while the previous "
                        "one is matched and written (a second core; the same output and report); default 0: serial")
    p.add_argument("--encode-worker", choices=("process", "thread"), default="process",
                   help="with --encode-ahead: encode in a forked process (default; no GIL shared with the replay) "
                        "or a thread")
    p.set_defaults(func=_replay)


def _register_report(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("report", help="summarise a change report; PNG contact sheets of confirmed changes",
                       description="Print a change report (JSON Lines from objcd replay) for people, "
                                   "write contact sheets (keyframe crop, keyframe mask, live crop, live mask) "
                                   "of its confirmed changes, and score it against a synth-bag ground truth.")
    p.add_argument("report", help="report file (JSON Lines), or a bag with /changes (e.g. from objcd record): "
                                  "the report is then built from it (temporal voting) and written beside it")
    p.add_argument("--vote", default="3/5", metavar="K/N", help="building from a bag: K of the last N agree")
    p.add_argument("--drive", default="", help="building from a bag: the drive bag (live images for the sheets)")
    p.add_argument("--map", default="", help="building from a bag: the map bag (keyframe images for the sheets)")
    p.add_argument("--changes-topic", default="/changes", help="building from a bag: the ObjectChangeArray topic")
    p.add_argument("--sheets", default=None, help="contact sheet folder (default REPORT_sheets next to it)")
    p.add_argument("--no-sheets", action="store_true", help="summary only")
    p.add_argument("--ground-truth", default=None,
                   help="synth-bag ground_truth.json (default: the one named in the report, if any)")
    p.set_defaults(func=_report)


def _report(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from ..report.changes import evaluate, read_report
    from ..report.sheets import format_summary, write_contact_sheets

    src = Path(args.report)
    if src.is_dir() or src.suffix in (".mcap", ".db3"):
        from ..report.changes import build_report, frames_from_bag, write_report

        k, n = _vote(args.vote)
        frames, problem = frames_from_bag(src, args.changes_topic)
        if problem:
            print(f"objcd report: warning: {problem}", file=sys.stderr)
        header = {"frames": len(frames), "k": k, "n": n, "output_bag": str(src.resolve()),
                  "drive_bag": str(Path(args.drive).resolve()) if args.drive else "",
                  "map_bag": str(Path(args.map).resolve()) if args.map else "", "ground_truth": "",
                  "topics": {"live_image": "/camera/image_raw", "keyframe_image": "/map/camera/image_raw",
                             "change_mask": "/change_mask", "keyframe_change_mask": "/keyframe_change_mask",
                             "changes": args.changes_topic}}
        path = src.with_name(src.name + ".report.jsonl")
        write_report(path, build_report(frames, k, n), header)
        print(f"report: {path} ({len(frames)} frames from {src})")
        args.report = str(path)
    header, records = read_report(args.report)
    gt_path = args.ground_truth or header.get("ground_truth")
    ev = None
    if gt_path:
        if not Path(gt_path).is_file():
            raise FileNotFoundError(f"{gt_path}: no such ground-truth file")
        ev = evaluate(records, json.loads(Path(gt_path).read_text()))
    print(format_summary(header, records, ev))
    if not args.no_sheets:
        out = Path(args.sheets) if args.sheets else Path(args.report).with_name(Path(args.report).stem + "_sheets")
        files = write_contact_sheets(header, records, out)
        print(f"contact sheets: {files[0]} and {len(files) - 1} per-change PNGs in {out}" if files
              else "contact sheets: none (no confirmed changes)")
    return 0


def _parse_value(text: str):
    import yaml

    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def _vote(text: str) -> tuple[int, int]:
    try:
        k, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise ValueError(f"--vote must look like K/N, e.g. 3/5; got {text!r}") from None
    if not 1 <= k <= n:
        raise ValueError(f"--vote needs 1 <= K <= N, got {text!r}")
    return k, n


def _replay(args: argparse.Namespace) -> int:
    import json
    import os

    from .offline import LIVE_DEFAULTS, ReplayOptions, replay

    k, n = _vote(args.vote)
    overrides = {}
    for item in args.set:
        if "=" not in item:
            raise ValueError(f"--set takes NAME=VALUE, got {item!r}")
        name, value = item.split("=", 1)
        overrides[name] = _parse_value(value)
    topics = list(args.topics or LIVE_DEFAULTS)
    if len(topics) > 3:
        raise ValueError("--topics takes IMAGE [CAMERA_INFO [POSE]]")
    topics = [("" if t.lower() in ("", "none") else t) for t in topics] + ["", ""][: 3 - len(topics)]
    if not topics[0]:
        raise ValueError("--topics: the image topic cannot be empty")
    import torch

    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "0")) or torch.get_num_threads())
    if args.max_chunk_bytes is not None:
        overrides["max_chunk_bytes"] = args.max_chunk_bytes
    from ..ros.rosio import StopFlag

    stop = StopFlag()  # SIGINT / SIGTERM: finish the frame, write the partial report, exit 130
    opts = ReplayOptions(drive=args.drive, out=args.out, map=args.map, params=args.params, image_topic=topics[0],
                         camera_info_topic=topics[1], pose_topic=topics[2], detections_topic=args.detections_topic,
                         storage=args.storage, report=args.report, ground_truth=args.ground_truth, vote_k=k,
                         vote_n=n, overrides=overrides, should_stop=stop, encode_ahead=args.encode_ahead,
                         encode_worker=args.encode_worker)
    summ = replay(opts, progress=not args.no_progress)
    print(summ.format())
    if args.summary_json:
        with open(args.summary_json, "w") as fh:
            json.dump(summ.as_dict(), fh, indent=1)
    if summ.output_error:
        print(f"objcd replay: error: {summ.output_error}" + (f"; report: {summ.report}" if summ.report else ""),
              file=sys.stderr)
        return 1
    if summ.stopped:
        print(f"objcd replay: interrupted after {summ.frames_read} frames; partial report: {summ.report}",
              file=sys.stderr)
        return 130
    if summ.problems:
        print(f"objcd replay: error: {summ.problems[0]}" + (f" (and {len(summ.problems) - 1} more problems)"
                                                           if len(summ.problems) > 1 else ""), file=sys.stderr)
        return 1
    return 0


def _play(args: argparse.Namespace) -> int:
    from ..ros.rosio import StopFlag, parse_remaps, play, ros_node

    remap = parse_remaps(args.remap)
    stop = StopFlag()
    with ros_node("objcd_play") as node:
        st = play(node, args.bag, rate=args.rate, clock=args.clock, topics=args.topics, remap=remap,
                  latch=args.latch, wait_s=args.wait, hold_s=args.hold, should_stop=stop)
    if args.wait > 0 and st.unsubscribed:
        print(f"objcd play: warning: no subscriber on {', '.join(st.unsubscribed)} after waiting {args.wait:g} s "
              f"(played anyway; is the node running, on this ROS_DOMAIN_ID, with these topic names?)",
              file=sys.stderr)
    per = ", ".join(f"{t} {n}" for t, n in sorted(st.per_topic.items()))
    print(f"played {st.published} messages in {st.duration_s:.1f} s ({per})")
    if st.problem:
        print(f"objcd play: warning: {st.problem}", file=sys.stderr)
        return 1
    return 130 if stop.stop else 0


def _record(args: argparse.Namespace) -> int:
    from ..ros.rosio import StopFlag, record, ros_node

    if bool(args.out) == bool(args.out_opt):
        raise ValueError("give the output bag folder once: OUT or -o/--out OUT")
    out = args.out or args.out_opt
    stop = StopFlag()
    with ros_node("objcd_record") as node:
        counts = record(node, out, args.topics, args.storage, args.duration, args.idle, stop,
                        args.ready_file, args.idle_topics, args.subscribed_file)
    per = ", ".join(f"{t} {n}" for t, n in sorted(counts.items())) or "nothing"
    print(f"recorded {sum(counts.values())} messages to {out} ({per})")
    return 0

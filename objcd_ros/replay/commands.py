"""CLI subcommands of bag replay: play, record, replay, report."""
from __future__ import annotations

import argparse
import sys


def register(sub: argparse._SubParsersAction) -> None:
    """Add the replay subcommands."""
    p = sub.add_parser("play", help="publish a rosbag2 bag into ROS 2 (rclpy), at the recorded rate",
                       description="Publish a bag's messages with their real types at the recorded rate "
                                   "(or --rate times it). Topics named *keyframe* (after --remap) are latched "
                                   "(reliable, transient-local), the rest reliable + volatile.")
    p.add_argument("bag", help="bag folder, .mcap or .db3")
    p.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default 1.0)")
    p.add_argument("--clock", action="store_true", help="publish /clock with the bag time")
    p.add_argument("--topics", nargs="+", default=None, help="play only these topics")
    p.add_argument("--remap", nargs="+", default=[], metavar="FROM:=TO", help="publish topic FROM as TO")
    p.add_argument("--latch", nargs="+", default=[], help="also latch these topics (transient-local)")
    p.add_argument("--wait", type=float, default=0.0, metavar="SEC",
                   help="wait up to SEC for a subscriber on every topic before starting")
    p.add_argument("--hold", type=float, default=0.5, metavar="SEC",
                   help="keep publishers alive SEC after the last message (default 0.5)")
    p.set_defaults(func=_play)

    p = sub.add_parser("record", help="record ROS 2 topics into a rosbag2 bag (rclpy; MCAP by default)",
                       description="Subscribe to the given topics (each with its publishers' reliability and "
                                   "durability) and write every message, stamped with its receive time. "
                                   "Stops on SIGINT/SIGTERM, --duration or --idle.")
    p.add_argument("out", help="output bag folder (must not exist)")
    p.add_argument("--topics", nargs="+", required=True)
    p.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
    p.add_argument("--duration", type=float, default=0.0, help="stop after SEC (default: no limit)")
    p.add_argument("--idle", type=float, default=0.0, help="stop SEC after the last message (default: never)")
    p.add_argument("--ready-file", default=None, help="write this file once subscribed (for scripts)")
    p.set_defaults(func=_record)

    _register_report(sub)


def _register_report(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("report", help="summarise a change report; PNG contact sheets of confirmed changes",
                       description="Print a change report (JSON Lines from objcd replay) for people, "
                                   "write contact sheets (keyframe crop, keyframe mask, live crop, live mask) "
                                   "of its confirmed changes, and score it against a synth-bag ground truth.")
    p.add_argument("report", help="report file (JSON Lines)")
    p.add_argument("--sheets", default=None, help="contact sheet folder (default REPORT_sheets next to it)")
    p.add_argument("--no-sheets", action="store_true", help="summary only")
    p.add_argument("--ground-truth", default=None,
                   help="synth-bag ground_truth.json (default: the one named in the report, if any)")
    p.set_defaults(func=_report)


def _report(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from .report import evaluate, read_report
    from .sheets import format_summary, write_contact_sheets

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


def _ros_node(name: str):
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    return rclpy.create_node(name)


def _play(args: argparse.Namespace) -> int:
    import rclpy

    from .rosio import StopFlag, parse_remaps, play

    remap = parse_remaps(args.remap)
    stop = StopFlag()
    node = _ros_node("objcd_play")
    try:
        st = play(node, args.bag, rate=args.rate, clock=args.clock, topics=args.topics, remap=remap,
                  latch=args.latch, wait_s=args.wait, hold_s=args.hold, should_stop=stop)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    per = ", ".join(f"{t} {n}" for t, n in sorted(st.per_topic.items()))
    print(f"played {st.published} messages in {st.duration_s:.1f} s ({per})")
    if st.problem:
        print(f"objcd play: warning: {st.problem}", file=sys.stderr)
        return 1
    return 130 if stop.stop else 0


def _record(args: argparse.Namespace) -> int:
    import rclpy

    from .rosio import StopFlag, record

    stop = StopFlag()
    node = _ros_node("objcd_record")
    try:
        counts = record(node, args.out, args.topics, args.storage, args.duration, args.idle, stop,
                        args.ready_file)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    per = ", ".join(f"{t} {n}" for t, n in sorted(counts.items())) or "nothing"
    print(f"recorded {sum(counts.values())} messages to {args.out} ({per})")
    return 0

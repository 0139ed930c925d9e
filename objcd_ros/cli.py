"""The ``objcd`` command: one CLI, one subcommand module per part of the project.

Each module in ``COMMAND_MODULES`` defines ``register(subparsers)``, which adds its
subcommands with ``set_defaults(func=...)``; ``func(args)`` returns an exit code.
Modules are imported only to build the parser, so ``objcd --help`` stays quick.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys
from typing import Optional, Sequence

COMMAND_MODULES = [
    "objcd_ros.geometry.commands",
    "objcd_ros.data.commands",
    "objcd_ros.data.import_commands",
    "objcd_ros.model.commands",
    "objcd_ros.replay.commands",
    "objcd_ros.train.commands",
    "objcd_ros.mapping.commands",
    "objcd_ros.fleet.commands",
]


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser with every registered subcommand."""
    parser = argparse.ArgumentParser(
        prog="objcd",
        description="Object-level scene change detection (OBJ-CDNet / EGMNet) tools.",
    )
    from . import __version__

    parser.add_argument("--version", action="version", version=f"objcd {__version__}")
    parser.add_argument("--config-dir", action="store_true",
                        help="print the folder of the shipped config files (change_node.yaml, "
                             "fastdds_large_images.xml) and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def quiet_broken_pipe() -> int:
    """The reader of stdout went away (``objcd ... | head``): no "Broken pipe" message at exit;
    returns 141 (128 + SIGPIPE), what a shell reports for a tool ended by SIGPIPE."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass
    return 141


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of ``objcd``; returns the process exit code."""
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        if args.config_dir:
            print(config_dir())
            return 0
        if not getattr(args, "func", None):
            parser.print_help()
            return 2
        return _run(args)
    except BrokenPipeError:
        return quiet_broken_pipe()


def config_dir() -> str:
    """``<prefix>/share/objcd_ros/config`` of an installed package, else the source checkout's ``config/``."""
    from pathlib import Path

    try:
        from ament_index_python.packages import get_package_share_directory

        share = Path(get_package_share_directory("objcd_ros")) / "config"
        if share.is_dir():
            return str(share)
    except Exception:  # not installed through ament (an editable / source install)
        pass
    return str(Path(__file__).resolve().parents[1] / "config")


def _run(args: argparse.Namespace) -> int:
    try:
        return int(args.func(args) or 0)
    except BrokenPipeError:  # an OSError, but not the user's error: main() ends quietly
        raise
    except KeyboardInterrupt:
        return 130
    except (OSError, ValueError) as exc:  # user errors: one clear line, no traceback
        print(f"objcd {args.command}: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())

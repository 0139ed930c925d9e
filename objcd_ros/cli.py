"""The ``objcd`` command: one CLI, one subcommand module per part of the project.

Each module in ``COMMAND_MODULES`` defines ``register(subparsers)``, which adds its
subcommands with ``set_defaults(func=...)``; ``func(args)`` returns an exit code.
Modules are imported only to build the parser, so ``objcd --help`` stays quick.
"""
from __future__ import annotations

import argparse
import importlib
import sys
from typing import Optional, Sequence

COMMAND_MODULES = [
    "objcd_ros.geometry.commands",
    "objcd_ros.data.commands",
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
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of ``objcd``; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except (OSError, ValueError) as exc:  # user errors: one clear line, no traceback
        print(f"objcd {args.command}: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())

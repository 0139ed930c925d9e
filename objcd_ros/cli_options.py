"""Options several ``objcd`` subcommands share, declared once (rclpy-free, imports nothing heavy)."""
from __future__ import annotations

import argparse

PARAMS_HELP = "change_node parameter file, e.g. config/change_node.yaml"


def add_run_options(p: argparse.ArgumentParser, set_help: str, metavar: str = "KEY=VALUE",
                    progress_help: str = "no progress bar") -> None:
    """``--params FILE``, ``--set KEY=VALUE ...`` (several values, and repeatable: ``--set a=1 --set
    b=2`` is ``--set a=1 b=2``) and ``--no-progress``: the options of the commands that run the change
    pipeline over bags (``objcd replay``, ``objcd map build|update``, ``objcd fleet``)."""
    p.add_argument("--params", default=None, help=PARAMS_HELP)
    p.add_argument("--set", action="extend", nargs="+", default=[], metavar=metavar, help=set_help)
    p.add_argument("--no-progress", action="store_true", help=progress_help)

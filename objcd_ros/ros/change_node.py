"""Entry point of ``change_node``.

The node (subscriptions to live images and map keyframes, OBJ-CDNet, publishers)
is not implemented yet; until it is, this entry point says so and exits with 1
rather than pretending to run.
"""
from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> int:
    """Report that the node is not implemented yet; exit code 1."""
    print("change_node: not implemented yet (see README 'Status'); exiting.", file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())

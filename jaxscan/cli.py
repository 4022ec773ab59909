"""The `jaxscan` command line: parses arguments, calls down, and is never imported from below."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with one subparser per subcommand."""
    from jaxscan import __version__

    parser = argparse.ArgumentParser(
        prog="jaxscan",
        description=(
            "Differentiable simulator of a scanning laser rangefinder and of observers that "
            "estimate a rigid target's pose and size from its ranges."
        ),
    )
    parser.add_argument("--version", action="version", version=f"jaxscan {__version__}")
    parser.add_subparsers(dest="command", metavar="COMMAND")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `jaxscan` console script; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())

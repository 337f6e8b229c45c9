"""The ``nightday`` command line: one small module per subcommand over the public API."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

from nightday import __version__
from nightday.errors import NightdayError

__all__ = ["main", "build_parser"]

_SUBCOMMANDS = ("vlad", "translate", "train", "index", "localize", "evaluate", "demo")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand registered."""
    import importlib

    parser = argparse.ArgumentParser(
        prog="nightday",
        description="Night-to-day translation (ToDayGAN) and DenseVLAD retrieval for visual localization.",
    )
    parser.add_argument("--version", action="version", version=f"nightday {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-v info, -vv debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _SUBCOMMANDS:
        try:
            module = importlib.import_module(f"nightday.cli._{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"nightday.cli._{name}":
                raise
            continue
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``nightday`` console script; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except NightdayError as exc:
        print(f"nightday {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        hint = getattr(args, "on_interrupt", None)  # what a rerun picks up, for the commands that resume
        print(f"nightday {args.command}: interrupted" + (f"; {hint}" if hint else ""), file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

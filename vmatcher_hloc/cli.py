"""``vmatcher-hloc`` command line: one sub-command group per room of the package.

Each room exposes ``add_subcommands(subparsers)``; a sub-command sets ``func`` (args -> exit code).
Errors that are the user's fault (bad file, bad image, wrong checkpoint) are printed as one line with a
non-zero exit code, never as a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from .errors import VMatcherError

#: rooms that contribute sub-commands, imported lazily so one broken optional room cannot break the CLI
ROOMS = (
    "vmatcher_hloc.api",
    "vmatcher_hloc.demo",
    "vmatcher_hloc.weights",
    "vmatcher_hloc.pairs",
    "vmatcher_hloc.matching",
    "vmatcher_hloc.train",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vmatcher-hloc", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    subparsers = parser.add_subparsers(dest="command", required=True)
    for room in ROOMS:
        try:
            module = importlib.import_module(room)
        except ModuleNotFoundError as err:
            if err.name == room:  # room not written yet
                continue
            raise
        if hasattr(module, "add_subcommands"):
            module.add_subcommands(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="[%(asctime)s %(name)s %(levelname)s] %(message)s", datefmt="%H:%M:%S")
    try:
        return int(args.func(args) or 0)
    except (VMatcherError, FileNotFoundError, ValueError) as err:
        if args.verbose:
            raise
        print(f"vmatcher-hloc {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

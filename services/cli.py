"""`armctl`: one console entry; each command family registers itself from its own module.

Exit status: 0 success, 1 the operation did not succeed (unreachable, rejected, aborted), 2 a bad
argument (one line on stderr).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from typing import NoReturn

# Each module defines `add_commands(subparsers)`; its commands set `func(args) -> int`.
COMMAND_MODULES = ("services.cli_kinematics", "services.cli_launcher", "services.cli_tui", "services.cli_trajectory")


class OneLineParser(argparse.ArgumentParser):
    """argparse, but a bad argument is one line and exit status 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="armctl", description="Control a small servo robot arm over Eclipse Zenoh.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    for name in COMMAND_MODULES:
        importlib.import_module(name).add_commands(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())

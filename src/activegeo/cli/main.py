"""Entry point of the ``activegeo`` command.

Each command group lives in its own module exposing ``register(subparsers)``; the parser
stores a ``func(args) -> int`` on the namespace.  A :class:`UserError` anywhere becomes one
line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from activegeo.utils.errors import UserError

# command group modules, in the order they appear in --help
COMMAND_MODULES = [
    "activegeo.cli.data",
    "activegeo.cli.train",
    "activegeo.cli.eval",
    "activegeo.cli.demo",
    "activegeo.cli.reproduce",
    "activegeo.cli.report",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="activegeo",
        description="Active cross-view object geo-localization (ActiveMoPT) on SynthGeo or real data.",
    )
    subparsers = parser.add_subparsers(dest="command", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"activegeo: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("activegeo: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

"""``cohaptic``: one console script, one module per subcommand in ``cohaptic.commands``.

Each command module defines ``register(subparsers)``, which adds its parser and sets
``func`` to a handler taking the parsed args and returning an exit code. Modules import
their heavy dependencies inside the handler so that ``cohaptic --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from .engine.errors import CohapticError

# Subcommand name -> module. The order is the order of ``cohaptic --help``.
COMMANDS = {
    "demo": "cohaptic.commands.demo",
    "site": "cohaptic.commands.site",
    "simulate": "cohaptic.commands.simulate",
    "analyze": "cohaptic.commands.analyze",
    "optimize": "cohaptic.commands.optimize",
    "sweep": "cohaptic.commands.sweep",
    "schedule": "cohaptic.commands.schedule",
    "compose": "cohaptic.commands.compose",
    "certs": "cohaptic.commands.certs",
    "tokens": "cohaptic.commands.tokens",
    "mirror": "cohaptic.commands.mirror",
    "probe": "cohaptic.commands.probe",
    "report": "cohaptic.commands.report",
    "netpath": "cohaptic.commands.netpath",
}


def build_parser() -> argparse.ArgumentParser:
    """The ``cohaptic`` argument parser with every subcommand registered."""
    parser = argparse.ArgumentParser(
        prog="cohaptic", description="Collaborative haptics over real networks."
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module_name in COMMANDS.values():
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name == module_name:
                continue  # that command is not built yet
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """The ``cohaptic`` entry point: run the subcommand; a CohapticError is one line and status 2."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except CohapticError as exc:
        print(f"cohaptic {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())

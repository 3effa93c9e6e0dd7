"""``hybrid-agent serve | train | play | analyze``.

Each subcommand lives in its own module exposing ``HELP``, ``add_arguments(parser)`` and
``run(args) -> int``. Command modules import only argparse-level things at the top and do their
heavy imports (torch, fastapi) inside ``run``, so ``--help`` is quick and a missing optional
dependency only affects the command that needs it.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

COMMANDS = {
    "serve": "api.server",
    "train": "hybrid_agent.training.train_command",
    "play": "hybrid_agent.training.play_command",
    "analyze": "hybrid_agent.analysis.analyze_command",
}


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hybrid-agent", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(module_name)
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_module=module)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    return int(args._module.run(args))


if __name__ == "__main__":
    sys.exit(main())

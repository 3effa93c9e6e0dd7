"""``hybrid-agent train | play | analyze | planner`` (``api.cli``, the console script, adds
``serve``).

Each subcommand lives in its own module exposing ``HELP``, ``add_arguments(parser)`` and
``run(args) -> int``. Command modules import only argparse-level things at the top and do their
heavy imports (torch, fastapi) inside ``run``, so ``--help`` is quick and a missing optional
dependency only affects the command that needs it. The library's commands are listed here; the
web layer, which imports the library and never the other way round, adds its own.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Mapping, Sequence

from hybrid_agent import __version__

COMMANDS = {
    "train": "hybrid_agent.commands.train",
    "play": "hybrid_agent.commands.play",
    "analyze": "hybrid_agent.commands.analyze",
    "planner": "hybrid_agent.commands.planner",
}


def _parser(commands: Mapping[str, str]) -> argparse.ArgumentParser:
    names = "|".join(commands)
    # `python -m hybrid_agent` runs the library's commands only: point at the console script.
    epilog = None if "serve" in commands else "The HTTP service is `hybrid-agent serve`."
    parser = argparse.ArgumentParser(
        prog="hybrid-agent", description=f"hybrid-agent {names}", epilog=epilog
    )
    parser.add_argument("--version", action="version", version=f"hybrid-agent {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, module_name in commands.items():
        module = importlib.import_module(module_name)
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_module=module)
    return parser


def main(argv: Sequence[str] | None = None, *, commands: Mapping[str, str] = COMMANDS) -> int:
    """Run one of ``commands`` (name -> module) as ``argv`` says."""
    args = _parser(commands).parse_args(argv)
    return int(args._module.run(args))


if __name__ == "__main__":
    sys.exit(main())

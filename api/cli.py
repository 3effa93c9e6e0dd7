"""The ``hybrid-agent`` console script: ``serve`` (the HTTP service) and the library's commands.

``serve`` lives here, in the web layer, so the library (``hybrid_agent.cli``) never imports it.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from hybrid_agent import cli

COMMANDS = {"serve": "api.server", **cli.COMMANDS}


def main(argv: Sequence[str] | None = None) -> int:
    return cli.main(argv, commands=COMMANDS)


if __name__ == "__main__":
    sys.exit(main())

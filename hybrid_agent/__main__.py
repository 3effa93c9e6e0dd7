"""``python -m hybrid_agent``: the library's commands (``train``, ``play``, ``analyze``,
``planner``), as :mod:`hybrid_agent.cli` defines them.

``serve`` is not among them: the HTTP service lives in the web layer, which the library never
imports; the console script ``hybrid-agent`` (``api.cli``) adds it: ``hybrid-agent serve``.
"""

from __future__ import annotations

import sys

from hybrid_agent.cli import main

if __name__ == "__main__":
    sys.exit(main())

"""``hybrid-agent serve``: the HTTP service under uvicorn (SQLite, the rules planner by default)."""

from __future__ import annotations

import argparse
import sys

HELP = "Serve the HTTP API (default http://127.0.0.1:8000; SQLite under the data directory)."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", help="Bind address (default: settings, 127.0.0.1).")
    parser.add_argument("--port", type=int, help="Port (default: settings, 8000).")
    parser.add_argument("--data-dir", help="Data directory (default: settings, ./data).")
    parser.add_argument(
        "--log-level",
        default="info",
        choices=["critical", "error", "warning", "info", "debug"],
        help="uvicorn log level.",
    )


def run(args: argparse.Namespace) -> int:
    import logging

    import uvicorn
    from pydantic import ValidationError

    from api.app import create_app
    from api.auth import check_bind
    from hybrid_agent.config import get_settings

    overrides = {
        k: v
        for k, v in (("host", args.host), ("port", args.port), ("data_dir", args.data_dir))
        if v is not None
    }
    try:
        settings = get_settings(**overrides)
    except ValidationError as e:
        for error in e.errors(include_url=False, include_input=False):
            where = ".".join(str(part) for part in error["loc"]) or "settings"
            print(f"hybrid-agent serve: invalid setting {where}: {error['msg']}", file=sys.stderr)
        return 2
    try:
        check_bind(settings.host, settings)
    except ValueError as e:
        print(f"hybrid-agent serve: {e}", file=sys.stderr)
        return 2
    # uvicorn configures only its own loggers; this shows the service's (startup, recovery).
    logging.basicConfig(level=args.log_level.upper(), format="%(levelname)s:     %(message)s")
    logging.getLogger("alembic").setLevel(logging.WARNING)
    app = create_app(settings)
    uvicorn.run(app, host=settings.host, port=settings.port, log_level=args.log_level)
    return 0

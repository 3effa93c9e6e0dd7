"""``hybrid-agent analyze``: a failure-analysis report on stored episodes, from the local store."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = "Analyse stored episodes: findings, suggestions and plots as JSON, Markdown or HTML."


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("episode_ids", nargs="*", metavar="EPISODE_ID", help="Episodes to analyse.")
    p.add_argument("--model", help="Instead of ids: the newest episodes of this model.")
    p.add_argument("--env-id", help="Instead of ids: the newest episodes of this env.")
    p.add_argument("--last", type=int, default=10, help="How many, with --model/--env-id.")
    p.add_argument("--baseline", nargs="+", metavar="ID", help="Episodes to compare with.")
    p.add_argument("--planner", choices=["rules", "llm"], help="Default: from settings.")
    p.add_argument("--format", choices=["json", "md", "html"], default="md")
    p.add_argument("-o", "--output", type=Path, help="Write here instead of standard output.")


def run(args: argparse.Namespace) -> int:
    import json

    from pydantic import ValidationError

    from hybrid_agent.analysis.render_html import render_html
    from hybrid_agent.analysis.render_markdown import render_markdown
    from hybrid_agent.analysis.service import (
        AnalysisError,
        EpisodeSelection,
        planner_for,
        run_analysis,
    )
    from hybrid_agent.config import get_settings
    from hybrid_agent.store import open_store

    try:
        selection = EpisodeSelection(
            episode_ids=args.episode_ids or None,
            model=args.model,
            env_id=args.env_id,
            last=args.last,
        )
        baseline = EpisodeSelection(episode_ids=args.baseline) if args.baseline else None
    except ValidationError as e:
        print(f"error: {e.errors()[0]['msg'].removeprefix('Value error, ')}", file=sys.stderr)
        return 2
    settings = get_settings()
    store = open_store(settings)
    try:
        with planner_for(settings, args.planner) as planner:
            report = run_analysis(store, selection, planner=planner, baseline=baseline)
    except AnalysisError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    finally:
        store.close()
    if args.format == "json":
        text = json.dumps(report.to_json(), indent=2) + "\n"
    else:
        text = render_html(report) if args.format == "html" else render_markdown(report)
    if args.output is None:
        sys.stdout.write(text)
    else:
        args.output.write_text(text, encoding="utf-8")
    print(f"analysis {report.id}: {len(report.analysis.findings)} findings", file=sys.stderr)
    return 0

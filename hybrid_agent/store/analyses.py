"""Failure-analysis reports in the store: a row for the report, PNG files for its plots.

The row holds the :class:`Analysis` and :class:`EpisodeDigest` as JSON and the Markdown text;
``analyses/<id>/`` under the artifacts root holds ``report.json`` (the planner call that
produced the analysis and the plot list) and one PNG per plot. Files are staged and renamed into
place before the row is committed; if the commit fails the directory goes again, so a report is
stored whole or not at all.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

from sqlalchemy import select

from hybrid_agent.contracts import Analysis, EpisodeDigest, PlannerCall, Plot, Report
from hybrid_agent.store.db import Store
from hybrid_agent.store.rows import AnalysisRow, is_id, new_id, utcnow

KIND = "analyses"
META_FILE = "report.json"


class AnalysisRepository:
    def __init__(self, store: Store) -> None:
        self.store = store

    def save(self, report: Report, *, markdown: Callable[[Report], str]) -> Report:
        """Store ``report`` under a new id; return it with its id and creation time.

        ``markdown`` renders the text kept in the row, from the report as saved (id and time
        set); the caller passes the renderer because rendering belongs to the analysis layer.
        """
        report_id, created = new_id(), utcnow()
        saved = Report(
            analysis=report.analysis,
            digest=report.digest,
            planner_call=report.planner_call,
            plots=report.plots,
            id=report_id,
            created_at=created,
            baseline_episode_ids=report.baseline_episode_ids,
        )
        artifacts = self.store.artifacts
        with artifacts.staged(KIND, report_id) as staging:
            meta = {
                "planner_call": report.planner_call.model_dump(mode="json"),
                "plots": [{"name": p.name, "title": p.title} for p in report.plots],
            }
            (staging / META_FILE).write_text(json.dumps(meta), encoding="utf-8")
            for p in report.plots:
                (staging / f"{p.name}.png").write_bytes(p.png)
        try:
            with self.store.begin() as s:
                s.add(
                    AnalysisRow(
                        id=report_id,
                        created_at=created,
                        status="succeeded",
                        episode_ids=list(report.digest.episode_ids),
                        baseline_episode_ids=list(report.baseline_episode_ids),
                        planner=report.planner_call.backend,
                        analysis=report.analysis.model_dump(mode="json"),
                        digest=report.digest.model_dump(mode="json"),
                        markdown=markdown(saved),
                    )
                )
        except BaseException:
            artifacts.remove(KIND, report_id)
            raise
        return saved

    def recover(self, *, orphan_age_s: float = 3600.0) -> list[str]:
        """Delete report directories without a row (a crash between files and commit)."""

        def referenced(report_id: str) -> bool:
            return self.get_row(report_id) is not None

        return self.store.artifacts.remove_orphans(KIND, referenced, older_than_s=orphan_age_s)

    def get_row(self, report_id: str) -> AnalysisRow | None:
        if not is_id(report_id):  # no such row; and PostgreSQL refuses some strings (NUL)
            return None
        with self.store.read() as s:
            return s.get(AnalysisRow, report_id)

    def get(self, report_id: str) -> Report | None:
        """The stored report with its plots, or None for an unknown id."""
        row = self.get_row(report_id)
        if row is None or row.analysis is None or row.digest is None:
            return None
        directory = self.store.artifacts.dir_for(KIND, row.id)
        meta: dict[str, Any] = json.loads((directory / META_FILE).read_text(encoding="utf-8"))
        plots = [
            Plot(p["name"], p["title"], (directory / f"{p['name']}.png").read_bytes())
            for p in meta["plots"]
        ]
        return Report(
            analysis=Analysis.model_validate(row.analysis),
            digest=EpisodeDigest.model_validate(row.digest),
            planner_call=PlannerCall.model_validate(meta["planner_call"]),
            plots=plots,
            id=row.id,
            created_at=row.created_at,
            baseline_episode_ids=list(row.baseline_episode_ids),
        )

    def find(self, *, limit: int = 50, offset: int = 0) -> tuple[list[AnalysisRow], int]:
        """Newest first; one page and the total number of reports."""
        query = select(AnalysisRow).order_by(AnalysisRow.created_at.desc(), AnalysisRow.id)
        return self.store.page(query, limit=limit, offset=offset)

"""A failure-analysis report: the measured digest, the planner's analysis, its call, the plots.

``analysis.report.build_report`` makes one; the store keeps it (``store/analyses.py``) and the
HTTP API serves it. It lives here, below both, so the store need not import the analysis layer.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime
from typing import Any

from hybrid_agent.contracts.analysis import Analysis
from hybrid_agent.contracts.inputs import EpisodeDigest
from hybrid_agent.contracts.planner import PlannerCall


@dataclass(frozen=True)
class Plot:
    name: str  # identifier, also the PNG's file stem
    title: str
    png: bytes


@dataclass(frozen=True)
class Report:
    analysis: Analysis
    digest: EpisodeDigest
    planner_call: PlannerCall
    plots: list[Plot] = field(default_factory=list)
    id: str | None = None
    created_at: datetime | None = None
    baseline_episode_ids: list[str] = field(default_factory=list)

    @property
    def title(self) -> str:
        return f"Failure analysis: {self.digest.env_id}"

    def to_json(self) -> dict[str, Any]:
        """The JSON form: the analysis (findings, suggestions, narrative), digest and call."""
        return {
            "id": self.id,
            "created_at": self.created_at.isoformat() if self.created_at else None,
            "episode_ids": list(self.digest.episode_ids),
            "baseline_episode_ids": list(self.baseline_episode_ids),
            **self.analysis.model_dump(mode="json"),
            "digest": self.digest.model_dump(mode="json"),
            "planner_call": self.planner_call.model_dump(mode="json"),
            "plots": [p.name for p in self.plots],
        }

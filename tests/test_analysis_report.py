"""Reports end to end: a real Video Pinball episode, renderers, escaping, the LLM fallback,
the store round trip and the ``analyze`` command."""

from __future__ import annotations

import argparse
import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from analysis_fixtures import VP, pinball_episode
from openai_stub import OpenAIStub, chat_reply

from hybrid_agent.analysis.render_html import render_html
from hybrid_agent.analysis.render_markdown import md_code_block, md_text, render_markdown
from hybrid_agent.analysis.report import build_report
from hybrid_agent.commands import analyze as analyze_command
from hybrid_agent.config import PlannerSettings, get_settings
from hybrid_agent.contracts import Analysis, EpisodeRecord, Report, Suggestion
from hybrid_agent.planner.llm import LLMPlanner
from hybrid_agent.planner.rules import RulesPlanner, rules_analysis
from hybrid_agent.planner.wire import to_wire
from hybrid_agent.store import EpisodeRepository, Store, open_store
from hybrid_agent.store.analyses import KIND, AnalysisRepository


@pytest.fixture(scope="module")
def pinball() -> EpisodeRecord:
    return pinball_episode(seed=3, explore=None)


@pytest.fixture(scope="module")
def random_pinball() -> EpisodeRecord:
    return pinball_episode(seed=4, explore=1.0)


def stored_episode(store: Store, record: EpisodeRecord) -> str:
    repo = EpisodeRepository(store)
    row = repo.create(
        env_id=record.env_id,
        model=record.model,
        planner="rules",
        planner_mode="sync",
        every_n=100,
        seed=record.seed,
        max_steps=None,
    )
    repo.complete(row.id, record)
    return row.id


# --------------------------------------------------------------------------- end to end


def entropy_ratio(record: EpisodeRecord) -> float:
    p = np.bincount(record.steps["actions"], minlength=len(record.action_names)) / record.length
    p = p[p > 0]
    return float(-(p * np.log(p)).sum() / np.log(len(record.action_names)))


def test_report_on_a_real_pinball_episode(
    pinball: EpisodeRecord, random_pinball: EpisodeRecord
) -> None:
    report = build_report(
        [pinball],
        planner=RulesPlanner(),
        episode_ids=["p"],
        baseline=[random_pinball],
        baseline_ids=["r"],
    )
    d = report.digest
    assert d.env_id == VP and d.episodes == 1 and d.total_steps == pinball.length
    assert d.raw_returns == [pytest.approx(pinball.raw_return)]
    assert d.lives_lost == pinball.lives_lost and d.lengths == [pinball.length]
    assert d.baseline_mean_return == pytest.approx(random_pinball.raw_return)
    assert sum(d.action_histogram.values()) == pinball.length
    assert list(d.action_histogram) == pinball.action_names and "ball_y" in d.features
    assert len(pinball.strategies) > 0 and len(pinball.planner_calls) > 0  # the loop planned

    kinds = {f.kind for f in report.analysis.findings}
    # the detectors agree with an independent measurement of the same episode
    assert ("action_collapse" in kinds) == (
        entropy_ratio(pinball) < 0.35 or any(c == 0 for c in d.action_histogram.values())
    )
    assert entropy_ratio(random_pinball) > 0.8  # the random baseline explores evenly
    assert ("below_baseline" in kinds) == (pinball.raw_return < random_pinball.raw_return)
    for f in report.analysis.findings:
        assert f.evidence and f.summary
        assert all(e.episode_id in ("p", None) for e in f.evidence)
    # the rules planner narrates each measured finding
    assert all(f.kind in report.analysis.narrative for f in report.analysis.findings)
    assert report.planner_call.backend == "rules" and report.planner_call.capability == "analyze"

    names = [p.name for p in report.plots]
    assert names == ["returns", "actions", "lives", "q"]  # real Q-values from the executor
    assert all(p.png.startswith(b"\x89PNG") and len(p.png) > 5000 for p in report.plots)

    md = render_markdown(report)
    assert md.startswith(f"# Failure analysis: {VP}") and "## Findings" in md
    assert all(f"`{f.kind}`" in md for f in report.analysis.findings)
    html = render_html(report)
    assert html.count('src="data:image/png;base64,') == 4
    assert "<script" not in html and "http://" not in html and "https://" not in html
    as_json = json.loads(json.dumps(report.to_json()))
    fields = ("findings", "suggestions", "narrative")
    assert Analysis.model_validate({k: as_json[k] for k in fields}) == report.analysis


def test_a_collapsed_episode_is_reported_with_its_evidence(pinball: EpisodeRecord) -> None:
    fire = pinball.action_names.index("FIRE")
    steps = dict(pinball.steps, actions=np.full(pinball.length, fire, dtype=np.int16))
    collapsed = EpisodeRecord(
        env_id=VP,
        model=None,
        planner="rules",
        seed=0,
        steps=steps,
        action_names=pinball.action_names,
        truncated=True,
    )
    report = build_report([pinball, collapsed], planner=RulesPlanner(), episode_ids=["p", "c"])
    collapse = next(f for f in report.analysis.findings if f.kind == "action_collapse")
    assert collapse.severity == "critical" and "c" in [e.episode_id for e in collapse.evidence]
    assert any(s.target == "hyperparameters" for s in report.analysis.suggestions)


# --------------------------------------------------------------------------- escaping

HOSTILE = "<script>alert(1)</script> **bold** [x](javascript:alert(1)) `code` | pipe &amp;"


def hostile(record: EpisodeRecord) -> Report:
    base = build_report([record], planner=RulesPlanner(), with_plots=False)
    suggestion = Suggestion(
        target="hyperparameters", hyperparameters={"lr": 1e-4}, rationale="```\n" + HOSTILE
    )
    analysis = Analysis(
        findings=base.analysis.findings,
        suggestions=[suggestion],
        narrative=HOSTILE + "\nsecond line",
    )
    return Report(analysis=analysis, digest=base.digest, planner_call=base.planner_call)


def test_markdown_escapes_text_from_the_planner(pinball: EpisodeRecord) -> None:
    md = render_markdown(hostile(pinball))
    assert "<script>" not in md and "&lt;script>" in md
    assert "\\*\\*bold\\*\\*" in md and "\\[x\\]" in md and "\\`code\\`" in md
    assert "&amp;amp;" in md and "> second line" in md
    assert md_text("a\nb|c") == "a b\\|c"
    block = md_code_block("x ``` y")
    assert block.startswith("````\n") and block.endswith("\n````")


def test_html_escapes_text_from_the_planner(pinball: EpisodeRecord) -> None:
    html = render_html(hostile(pinball))
    assert "<script>" not in html and "&lt;script&gt;alert(1)&lt;/script&gt;" in html
    # the CSP's quotes are escaped as Jinja2 (markupsafe) spells them: ' is &#39;
    assert 'http-equiv="Content-Security-Policy"' in html and "default-src &#39;none&#39;" in html


# --------------------------------------------------------------------------- LLM backend


@pytest.fixture
def stub() -> Iterator[OpenAIStub]:
    with OpenAIStub() as s:
        yield s


def llm(stub: OpenAIStub) -> LLMPlanner:
    return LLMPlanner(settings=PlannerSettings(kind="llm", base_url=stub.base_url, max_retries=0))


def test_invalid_llm_analysis_falls_back_to_the_rules_narrative(
    stub: OpenAIStub, pinball: EpisodeRecord
) -> None:
    bad = {"findings": [], "suggestions": [], "narrative": 42}  # narrative must be text
    stub.script(chat_reply(bad), chat_reply({"narrative": "x" * 5000}))  # re-ask: too long
    planner = llm(stub)
    report = build_report([pinball], planner=planner, episode_ids=["p"], with_plots=False)
    planner.close()
    assert len(stub.requests) == 2  # the answer, then one repair attempt
    call = report.planner_call
    assert call.backend == "llm" and call.outcome == "fallback"
    assert call.fallback_reason is not None and call.fallback_reason.startswith("invalid")
    assert report.analysis.narrative == rules_analysis(report.digest).narrative
    assert "fallback" in render_markdown(report)  # the report says who wrote the narrative


def test_valid_llm_analysis_is_used(stub: OpenAIStub, pinball: EpisodeRecord) -> None:
    answer = Analysis(
        narrative="The agent explores evenly; scores come from bumpers.",
        suggestions=[
            Suggestion(
                target="hyperparameters",
                hyperparameters={"gamma": 0.995},
                rationale="Longer horizon.",
            )
        ],
    )
    stub.script(chat_reply(to_wire(answer)))
    planner = llm(stub)
    report = build_report([pinball], planner=planner, with_plots=False)
    planner.close()
    assert report.planner_call.outcome == "ok" and report.analysis.narrative == answer.narrative
    assert report.analysis.suggestions == answer.suggestions
    assert report.analysis.findings == report.digest.findings  # measured, not the LLM's


# --------------------------------------------------------------------------- store and CLI


def test_store_round_trip_and_atomic_save(store: Store, pinball: EpisodeRecord) -> None:
    repo = AnalysisRepository(store)
    report = build_report([pinball], planner=RulesPlanner(), episode_ids=["p"])
    saved = repo.save(report, markdown=render_markdown)
    assert saved.id is not None and saved.created_at is not None
    loaded = repo.get(saved.id)
    assert loaded is not None
    assert loaded.analysis == report.analysis and loaded.digest == report.digest
    assert loaded.planner_call == report.planner_call
    assert [(p.name, p.png) for p in loaded.plots] == [(p.name, p.png) for p in report.plots]
    row = repo.get_row(saved.id)
    assert row is not None and row.markdown == render_markdown(saved)
    rows, total = repo.find()
    assert total == 1 and rows[0].id == saved.id
    assert repo.get("0" * 32) is None

    def broken_commit() -> None:
        raise RuntimeError("database went away")

    store.begin = broken_commit  # type: ignore[assignment,method-assign]
    with pytest.raises(RuntimeError):
        repo.save(report, markdown=render_markdown)
    # the staged plot files went with the failed commit: only the first report is on disk
    assert [p.name for p in (store.artifacts.root / KIND).iterdir()] == [saved.id]


def _cli_args(*argv: object) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    analyze_command.add_arguments(parser)
    return parser.parse_args([str(a) for a in argv])


def test_analyze_command(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    pinball: EpisodeRecord,
    random_pinball: EpisodeRecord,
) -> None:
    monkeypatch.setenv("HYBRID_AGENT_DATA_DIR", str(tmp_path / "data"))
    s = open_store(get_settings())
    a, b = stored_episode(s, pinball), stored_episode(s, random_pinball)
    s.close()
    out = tmp_path / "report.html"
    assert analyze_command.run(_cli_args(a, "--baseline", b, "--format", "html", "-o", out)) == 0
    html = out.read_text()
    assert html.startswith("<!DOCTYPE html>") and "data:image/png;base64," in html
    assert "baseline mean return" in html and a in html
    assert "analysis " in capsys.readouterr().err

    assert analyze_command.run(_cli_args(a, "--format", "json")) == 0
    body = json.loads(capsys.readouterr().out)
    assert body["episode_ids"] == [a] and body["digest"]["env_id"] == VP

    assert analyze_command.run(_cli_args("f" * 32)) == 1
    assert "does not exist" in capsys.readouterr().err
    assert analyze_command.run(_cli_args()) == 2  # neither ids nor a model
    assert capsys.readouterr().err.startswith("error: give either `episode_ids` or `model`")

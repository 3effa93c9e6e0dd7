"""The HTML report's template: LLM-written text is shown as text, the page stays self-contained,
and the template ships with the package."""

from __future__ import annotations

import base64
import io
import tomllib
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from jinja2 import UndefinedError
from PIL import Image

import hybrid_agent.analysis.render_html as render_module
from hybrid_agent.analysis.digest import digest
from hybrid_agent.analysis.render_html import CSP, TEMPLATE, render_html
from hybrid_agent.contracts import (
    STEP_ARRAYS,
    Analysis,
    EpisodeRecord,
    PlannerCall,
    Plot,
    Report,
    Suggestion,
)
from hybrid_agent.contracts.analysis import Evidence, Finding

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = "<script>alert(1)</script>"
HANDLER = '<b onmouseover="alert(2)">hover</b>'
IMG = "<img src=x onerror=alert(3)>"
MARKUP = f"{SCRIPT} {HANDLER} {IMG} & 'quotes' \"too\""
# What the page may hold: the renderer's own elements, nothing an LLM could add.
TAGS = {"html", "head", "meta", "title", "style", "body", "h1", "h2", "p", "code", "table", "tr"}
TAGS |= {"td", "th", "ol", "ul", "li", "span", "pre", "div", "figure", "img", "figcaption"}


class Page(HTMLParser):
    """The parsed page: its tags with their attributes, and its text as a browser decodes it."""

    def __init__(self, html: str) -> None:
        super().__init__(convert_charrefs=True)
        self.tags: list[tuple[str, dict[str, str | None]]] = []
        self.text: list[str] = []
        self.narrative: list[str] = []
        self._in_narrative = False
        self.feed(html)
        self.close()

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.tags.append((tag, dict(attrs)))
        self._in_narrative = dict(attrs).get("class") == "narrative"

    def handle_endtag(self, tag: str) -> None:
        self._in_narrative = False

    def handle_data(self, data: str) -> None:
        self.text.append(data)
        if self._in_narrative:
            self.narrative.append(data)


def record() -> EpisodeRecord:
    n, rng = 300, np.random.default_rng(0)
    steps = {
        "actions": rng.integers(0, 3, n),
        "rewards": np.where(rng.random(n) < 0.1, 10.0, 0.0),
        "shaped_rewards": np.zeros(n),
        "lives": 3 - np.arange(n) // 100,
        "q_max": rng.normal(5, 1, n),
        "q_mean": rng.normal(4, 1, n),
        "q_taken": rng.normal(4.5, 1, n),
        "obs_hash": rng.integers(1, 2**63, n, dtype=np.uint64),
    }
    return EpisodeRecord(
        env_id="ALE/VideoPinball-v5",
        model=None,
        planner="llm",
        seed=0,
        steps={k: np.asarray(v).astype(STEP_ARRAYS[k]) for k, v in steps.items()},
        features={"ball_y": rng.normal(100, 10, n)},
        action_names=["NOOP", "FIRE", "UP"],
        truncated=True,
    )


def png() -> bytes:
    out = io.BytesIO()
    Image.new("RGB", (40, 20), "navy").save(out, format="PNG")
    return out.getvalue()


def llm_report() -> Report:
    """A report whose LLM-written parts (summary, evidence note, rationale, narrative) and
    plot title all carry markup."""
    finding = Finding(
        kind="other",
        severity="critical",
        summary="summary " + MARKUP,
        evidence=[Evidence(episode_id="a", step_start=3, note="note " + MARKUP)],
    )
    suggestion = Suggestion(
        target="hyperparameters", hyperparameters={"lr": 1e-4}, rationale="rationale " + MARKUP
    )
    narrative = f"  narrative {MARKUP}\n\nsecond line {HANDLER}\n"
    return Report(
        analysis=Analysis(findings=[finding], suggestions=[suggestion], narrative=narrative),
        digest=digest([record()], episode_ids=["a"]),
        planner_call=PlannerCall(capability="analyze", backend="llm", model="m"),
        plots=[Plot(name="returns", title="title " + IMG, png=png())],
    )


def test_llm_written_markup_is_shown_as_text() -> None:
    report = llm_report()
    html = render_html(report)
    assert "<script" not in html.lower() and "<b " not in html and "<img src=x" not in html
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in html
    assert "&lt;b onmouseover=&#34;alert(2)&#34;&gt;hover&lt;/b&gt;" in html

    page = Page(html)
    assert {tag for tag, _ in page.tags} <= TAGS
    handlers = [(t, a) for t, attrs in page.tags for a in attrs if a.startswith("on")]
    assert handlers == []
    # the browser shows each piece verbatim, as text
    text = "".join(page.text)
    for prefix in ("summary", "note", "rationale", "narrative"):
        assert f"{prefix} {MARKUP}" in text
    assert "".join(page.narrative) == report.analysis.narrative.strip()
    images = [attrs for tag, attrs in page.tags if tag == "img"]
    assert [im["alt"] for im in images] == ["title " + IMG]


def test_the_page_is_self_contained() -> None:
    report = llm_report()
    html = render_html(report)
    assert html.startswith("<!DOCTYPE html>\n") and html.endswith("</html>\n")
    assert "http://" not in html and "https://" not in html
    page = Page(html)
    metas = [a for t, a in page.tags if t == "meta"]
    (csp,) = [a["content"] for a in metas if a.get("http-equiv") == "Content-Security-Policy"]
    assert csp == CSP
    (image,) = [a for t, a in page.tags if t == "img"]
    encoded = base64.b64encode(report.plots[0].png).decode("ascii")
    assert image["src"] == "data:image/png;base64," + encoded
    for section in ("Findings", "Suggestions", "Narrative", "Plots", "Actions", "Features"):
        assert f"<h2>{section}</h2>" in html
    assert "ball_y" in html and "<th>share</th>" in html


def test_an_empty_report_says_so() -> None:
    full = llm_report()
    report = Report(
        analysis=Analysis(),
        digest=full.digest.model_copy(update={"features": {}}),
        planner_call=full.planner_call,
    )
    text = "".join(Page(render_html(report)).text)
    for line in ("No failure patterns were detected.", "None.", "(none)", "No plots."):
        assert line in text
    assert "No describer features recorded." in text


def test_the_environment_escapes_and_refuses_undefined_names() -> None:
    env = render_module._env
    assert env.from_string("{{ x }}").render(x="<b>") == "&lt;b&gt;"
    with pytest.raises(UndefinedError):
        env.get_template(TEMPLATE).render(report=llm_report(), csp=CSP)  # no `overview`


def test_the_template_ships_as_package_data() -> None:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    globs = config["tool"]["setuptools"]["package-data"]["hybrid_agent"]
    package = ROOT / "hybrid_agent"
    shipped = {p for g in globs for p in package.glob(g)}
    assert package / "analysis" / "templates" / TEMPLATE in shipped

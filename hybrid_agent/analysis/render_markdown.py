"""The report as Markdown (CommonMark + GitHub tables).

Text that may come from an LLM (narrative, rationales, notes) is escaped so it renders as the
characters it is: no raw HTML, no links, no emphasis it did not ask for in plain words.
"""

from __future__ import annotations

import json
import re

from hybrid_agent.analysis.report import evidence_line, overview_rows, suggestion_payload
from hybrid_agent.contracts import Report

# Inline formatting characters; block syntax can't start because every line we emit begins
# with our own marker (list item, quote, table cell).
_MD_SPECIAL = re.compile(r"([\\`*_\[\]|~])")


def md_text(text: str) -> str:
    """One line of inline text: formatting characters escaped, ``<``/``&`` as entities."""
    text = text.replace("&", "&amp;").replace("<", "&lt;")
    return _MD_SPECIAL.sub(r"\\\1", " ".join(text.split()))


def md_code_block(body: str, lang: str = "") -> str:
    """A fenced block whose fence is longer than any backtick run inside it."""
    longest = max((len(m) for m in re.findall(r"`+", body)), default=0)
    fence = "`" * max(3, longest + 1)
    return f"{fence}{lang}\n{body}\n{fence}"


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def render_markdown(report: Report) -> str:
    a, d = report.analysis, report.digest
    lines = [f"# {md_text(report.title)}", ""]
    if report.id:
        when = f", {report.created_at:%Y-%m-%d %H:%M} UTC" if report.created_at else ""
        lines += [f"Report `{report.id}`{when}", ""]
    lines += _table(["", ""], [[md_text(k), md_text(v)] for k, v in overview_rows(report)])

    lines += ["", "## Findings", ""]
    if not a.findings:
        lines.append("No failure patterns were detected.")
    for i, f in enumerate(a.findings, 1):
        lines.append(f"{i}. **{f.severity}** `{f.kind}`: {md_text(f.summary)}")
        lines += [f"   - {md_text(evidence_line(ev))}" for ev in f.evidence]

    lines += ["", "## Suggestions", ""]
    if not a.suggestions:
        lines.append("None.")
    for i, s in enumerate(a.suggestions, 1):
        payload = json.dumps(suggestion_payload(s), indent=2, sort_keys=True)
        lines += [f"{i}. `{s.target}`: {md_text(s.rationale)}", ""]
        lines += ["   " + line for line in md_code_block(payload, "json").splitlines()]
        lines.append("")

    lines += ["", "## Narrative", ""]
    narrative = [md_text(line) for line in a.narrative.splitlines() if line.strip()]
    lines += [f"> {line}  " for line in narrative] or ["(none)"]

    total = max(sum(d.action_histogram.values()), 1)
    lines += ["", "## Actions", ""]
    lines += _table(
        ["action", "steps", "share"],
        [[md_text(k), f"{v:,}", f"{v / total:.1%}"] for k, v in d.action_histogram.items()],
    )
    if d.features:
        lines += ["", "## Features", ""]
        lines += _table(
            ["feature", "mean", "min", "max"],
            [
                [md_text(k), f"{s.mean:.4g}", f"{s.min:.4g}", f"{s.max:.4g}"]
                for k, s in d.features.items()
            ],
        )
    if report.plots:
        lines += ["", f"Plots (in the HTML report): {', '.join(p.title for p in report.plots)}."]
    return "\n".join(lines) + "\n"

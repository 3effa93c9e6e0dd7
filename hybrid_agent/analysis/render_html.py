"""The report as one self-contained HTML page: inline CSS, plots as base64 PNG data URIs.

Nothing is fetched from anywhere (a Content-Security-Policy meta tag forbids it), there is no
script, and every piece of text goes through :func:`html.escape`, since the narrative and the
rationales may come from an LLM.
"""

from __future__ import annotations

import base64
import json
from html import escape

from hybrid_agent.analysis.report import evidence_line, overview_rows, suggestion_payload
from hybrid_agent.contracts import Report

# Only inline styles and data: images; no scripts, no network, no frames, no forms.
CSP = (
    "default-src 'none'; img-src data:; style-src 'unsafe-inline'; "
    "base-uri 'none'; form-action 'none'"
)

_STYLE = """
body { font: 15px/1.45 system-ui, sans-serif; max-width: 60rem; margin: 2rem auto;
       padding: 0 1rem; color: #1b1b1b; background: #fff; }
h1 { font-size: 1.6rem; } h2 { font-size: 1.25rem; margin-top: 2rem;
     border-bottom: 1px solid #ddd; }
table { border-collapse: collapse; margin: .5rem 0; }
td, th { border: 1px solid #ddd; padding: .25rem .6rem; text-align: left; vertical-align: top; }
th { background: #f4f4f4; }
.sev { font-weight: 600; padding: 0 .4rem; border-radius: .3rem; }
.critical { background: #fbd5d5; } .warning { background: #fdeccc; } .info { background: #dde9fb; }
code, pre { font: 13px/1.4 ui-monospace, monospace; }
pre { background: #f6f6f6; padding: .6rem; overflow-x: auto; }
.narrative { white-space: pre-wrap; background: #fafafa; border-left: 4px solid #bbb;
             padding: .6rem 1rem; }
figure { margin: 1.5rem 0; } img { max-width: 100%; height: auto; border: 1px solid #eee; }
figcaption { color: #555; font-size: .9rem; }
"""


def _e(text: object) -> str:
    return escape(str(text), quote=True)


def _table(rows: list[list[str]], header: list[str] | None = None) -> str:
    """A table from already-escaped cells."""
    head = "<tr>" + "".join(f"<th>{h}</th>" for h in header) + "</tr>" if header else ""
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table>{head}{body}</table>"


def _findings(report: Report) -> str:
    if not report.analysis.findings:
        return "<p>No failure patterns were detected.</p>"
    items = []
    for f in report.analysis.findings:
        evidence = "".join(f"<li>{_e(evidence_line(ev))}</li>" for ev in f.evidence)
        items.append(
            f'<li><span class="sev {_e(f.severity)}">{_e(f.severity)}</span> '
            f"<code>{_e(f.kind)}</code>: {_e(f.summary)}"
            + (f"<ul>{evidence}</ul>" if evidence else "")
            + "</li>"
        )
    return f"<ol>{''.join(items)}</ol>"


def _suggestions(report: Report) -> str:
    if not report.analysis.suggestions:
        return "<p>None.</p>"
    items = []
    for s in report.analysis.suggestions:
        payload = json.dumps(suggestion_payload(s), indent=2, sort_keys=True)
        items.append(
            f"<li><code>{_e(s.target)}</code>: {_e(s.rationale)}"
            f"<pre><code>{_e(payload)}</code></pre></li>"
        )
    return f"<ol>{''.join(items)}</ol>"


def _plots(report: Report) -> str:
    return "".join(
        f'<figure id="plot-{_e(p.name)}"><img alt="{_e(p.title)}" '
        f'src="data:image/png;base64,{base64.b64encode(p.png).decode("ascii")}">'
        f"<figcaption>{_e(p.title)}</figcaption></figure>"
        for p in report.plots
    )


def render_html(report: Report) -> str:
    d = report.digest
    total = max(sum(d.action_histogram.values()), 1)
    actions = _table(
        [[_e(k), f"{v:,}", f"{v / total:.1%}"] for k, v in d.action_histogram.items()],
        ["action", "steps", "share"],
    )
    features = (
        _table(
            [
                [_e(k), f"{s.mean:.4g}", f"{s.min:.4g}", f"{s.max:.4g}"]
                for k, s in d.features.items()
            ],
            ["feature", "mean", "min", "max"],
        )
        if d.features
        else "<p>No describer features recorded.</p>"
    )
    meta = f"<p>Report <code>{_e(report.id)}</code>" if report.id else "<p>"
    if report.created_at:
        meta += f" created {_e(report.created_at.strftime('%Y-%m-%d %H:%M'))} UTC"
    meta += "</p>"
    sections = [
        f"<h1>{_e(report.title)}</h1>",
        meta,
        _table([[_e(k), _e(v)] for k, v in overview_rows(report)]),
        "<h2>Findings</h2>",
        _findings(report),
        "<h2>Suggestions</h2>",
        _suggestions(report),
        "<h2>Narrative</h2>",
        f'<div class="narrative">{_e(report.analysis.narrative.strip() or "(none)")}</div>',
        "<h2>Plots</h2>",
        _plots(report) or "<p>No plots.</p>",
        "<h2>Actions</h2>",
        actions,
        "<h2>Features</h2>",
        features,
    ]
    return (
        "<!DOCTYPE html>\n"
        '<html lang="en"><head><meta charset="utf-8">'
        f'<meta http-equiv="Content-Security-Policy" content="{_e(CSP)}">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>{_e(report.title)}</title><style>{_STYLE}</style></head>"
        f"<body>{''.join(sections)}</body></html>\n"
    )

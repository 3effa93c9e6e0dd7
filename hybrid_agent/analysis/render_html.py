"""The report as one self-contained HTML page: inline CSS, plots as base64 PNG data URIs.

The page is rendered from the Jinja2 template ``templates/report.html.j2`` (package data), in an
environment built once with autoescape on and :class:`~jinja2.StrictUndefined`: every value the
template shows is HTML-escaped, since the narrative, the findings' summaries and the
suggestions' rationales may come from an LLM, and a misspelt name is an error rather than an
empty string. Nothing is fetched from anywhere (a Content-Security-Policy meta tag forbids it)
and there is no script.
"""

from __future__ import annotations

import base64
import json

from jinja2 import Environment, PackageLoader, StrictUndefined, select_autoescape

from hybrid_agent.analysis.report import evidence_line, overview_rows, suggestion_payload
from hybrid_agent.contracts import Report, Suggestion

# Only inline styles and data: images; no scripts, no network, no frames, no forms.
CSP = (
    "default-src 'none'; img-src data:; style-src 'unsafe-inline'; "
    "base-uri 'none'; form-action 'none'"
)

TEMPLATE = "report.html.j2"


def _base64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def _payload_json(s: Suggestion) -> str:
    """The structured change of a suggestion as indented JSON (plain text: the page escapes it)."""
    return json.dumps(suggestion_payload(s), indent=2, sort_keys=True)


_env = Environment(
    loader=PackageLoader("hybrid_agent.analysis", "templates"),
    # Escape everything: ``.html.j2`` by its extension, and any other template or string too.
    autoescape=select_autoescape(
        enabled_extensions=("html", "html.j2"), default=True, default_for_string=True
    ),
    undefined=StrictUndefined,
    trim_blocks=True,
    lstrip_blocks=True,
    keep_trailing_newline=True,
)
_env.filters.update(
    fmt=format,  # {{ n|fmt(",") }} is format(n, ","): numbers as the text of a cell
    base64=_base64,
    evidence_line=evidence_line,
    payload_json=_payload_json,
)
_template = _env.get_template(TEMPLATE)


def render_html(report: Report) -> str:
    return _template.render(report=report, csp=CSP, overview=overview_rows(report))

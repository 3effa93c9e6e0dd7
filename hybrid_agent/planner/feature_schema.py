"""The strategy schema an LLM is sent, narrowed to this environment's describer features.

Strict structured output can then only name features that exist (an ``enum``), and the
description tells the model each feature's range, so a threshold such as ``ball_y >= 160``
can be chosen with the scale in view. The answer is still checked by name afterwards.
"""

from __future__ import annotations

from typing import Any

from hybrid_agent.contracts import PlanningContext
from hybrid_agent.planner.checks import env_features


def _feature_nodes(schema: dict[str, Any]) -> list[dict[str, Any]]:
    """The ``when[].feature`` nodes of a (wire) Strategy schema: of its rules and of its
    lookahead, where it has them."""
    out = []
    for field, many in (("rules", True), ("lookahead", False)):
        node: Any = schema.get("properties", {}).get(field)
        if node is not None and "anyOf" in node:  # nullable on the wire: anyOf [x, null]
            kind = "array" if many else "object"
            node = next((n for n in node["anyOf"] if n.get("type") == kind), None)
        try:
            item = node["items"] if many else node
            out.append(item["properties"]["when"]["items"]["properties"]["feature"])
        except (KeyError, TypeError):
            continue
    return out


def narrow_to_features(schema: dict[str, Any], ctx: PlanningContext) -> dict[str, Any]:
    """``schema`` (mutated and returned) with the rule and lookahead features limited to the
    environment's (:func:`env_features`: those reported and those its describer ranges)."""
    names = sorted(env_features(ctx))
    if not names:
        return schema
    ranges = [
        f"{name} in [{low:g}, {high:g}]" for name, (low, high) in sorted(ctx.feature_ranges.items())
    ]
    for node in _feature_nodes(schema):
        node["enum"] = names
        node.pop("pattern", None)
        node["description"] = (
            "A describer feature of this environment"
            + (f"; ranges: {', '.join(ranges)}" if ranges else "")
            + "."
        )
    return schema

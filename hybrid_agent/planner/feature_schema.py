"""The strategy schema an LLM is sent, narrowed to this environment's describer features.

Strict structured output can then only name features that exist (an ``enum``), and the
description tells the model each feature's range, so a threshold such as ``ball_y >= 160``
can be chosen with the scale in view. The answer is still checked by name afterwards.
"""

from __future__ import annotations

from typing import Any

from hybrid_agent.contracts import PlanningContext
from hybrid_agent.planner.checks import env_features


def _feature_node(schema: dict[str, Any]) -> dict[str, Any] | None:
    """The ``rules[].when[].feature`` node of a (wire) Strategy schema, if it has one."""
    node: Any = schema.get("properties", {}).get("rules")
    if node is None:
        return None
    if "anyOf" in node:  # nullable lists are anyOf [array, null] on the wire
        node = next((n for n in node["anyOf"] if n.get("type") == "array"), None)
    try:
        return node["items"]["properties"]["when"]["items"]["properties"]["feature"]
    except (KeyError, TypeError):
        return None


def narrow_to_features(schema: dict[str, Any], ctx: PlanningContext) -> dict[str, Any]:
    """``schema`` (mutated and returned) with the rule features limited to the environment's
    (:func:`env_features`: those reported and those its describer ranges)."""
    node = _feature_node(schema)
    names = sorted(env_features(ctx))
    if node is None or not names:
        return schema
    node["enum"] = names
    node.pop("pattern", None)
    ranges = [
        f"{name} in [{low:g}, {high:g}]" for name, (low, high) in sorted(ctx.feature_ranges.items())
    ]
    node["description"] = (
        "A describer feature of this environment"
        + (f"; ranges: {', '.join(ranges)}" if ranges else "")
        + "."
    )
    return schema

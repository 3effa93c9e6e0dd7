"""The strategy schema an LLM is sent, narrowed to this environment's names.

Every name a strategy may use becomes an ``enum`` of the names the request has: the describer
features its rules and lookahead compare (with each feature's range in the description, so a
threshold such as ``ball_y >= 160`` is chosen with the scale in view), the actions it biases,
allows or probes, and the skill it acts with (null only, when the registry has none). Strict
structured output, and a server's grammar, can then only produce names that exist; the answer
is still checked by name afterwards (:mod:`.checks`).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from hybrid_agent.contracts import PlanningContext
from hybrid_agent.planner.checks import env_features

Schema = dict[str, Any]
ACTION_LISTS = ("allowed_actions", "probe_actions")  # lists of action names
ACTION_MAPS = ("action_bias",)  # action name -> bias, as key/value pairs on the wire


def _branches(node: Any) -> Iterator[Schema]:
    """``node`` itself, or each branch of a nullable ``anyOf``."""
    if isinstance(node, dict) and "anyOf" in node:
        yield from (b for b in node["anyOf"] if isinstance(b, dict))
    elif isinstance(node, dict):
        yield node


def _objects(node: Any) -> Iterator[Schema]:
    """Every object node of a schema, depth first."""
    for branch in _branches(node):
        if branch.get("type") == "object":
            yield branch
            for sub in branch.get("properties", {}).values():
                yield from _objects(sub)
        elif branch.get("type") == "array":
            yield from _objects(branch.get("items"))


def _limit(node: Schema, names: list[str], description: str | None = None) -> None:
    node["enum"] = names
    node.pop("pattern", None)
    if description is not None:
        node["description"] = description


def narrow_to_context(schema: Schema, ctx: PlanningContext) -> Schema:
    """``schema`` (a wire Strategy schema; mutated and returned) with its features, actions and
    skill limited to ``ctx``'s."""
    features = sorted(env_features(ctx))
    ranges = [
        f"{n} in [{low:g}, {high:g}]" for n, (low, high) in sorted(ctx.feature_ranges.items())
    ]
    feature_text = (
        "A describer feature of this environment"
        + (f"; ranges: {', '.join(ranges)}" if ranges else "")
        + "."
    )
    actions = list(ctx.action_names)
    for obj in list(_objects(schema)):
        props = obj.get("properties", {})
        if features and "feature" in props and "op" in props:  # a rule's condition
            _limit(props["feature"], features, feature_text)
        for name in ACTION_LISTS:
            for branch in _branches(props.get(name)):
                if branch.get("type") == "array" and isinstance(branch.get("items"), dict):
                    _limit(branch["items"], actions)
        for name in ACTION_MAPS:
            for branch in _branches(props.get(name)):
                pair = branch.get("items", {}) if branch.get("type") == "array" else {}
                if "key" in pair.get("properties", {}):
                    _limit(pair["properties"]["key"], actions)
        if "idle_action" in props:
            _limit(props["idle_action"], actions)
        if "skill" in props:
            _narrow_skill(props, list(ctx.skills))
    return schema


def _narrow_skill(props: Schema, skills: list[str]) -> None:
    node = props["skill"]
    if not skills:  # no skill to choose: only null (the default executor) is a valid answer
        props["skill"] = {"type": "null", "description": node.get("description", "")}
        return
    for branch in _branches(node):
        if branch.get("type") == "string":
            _limit(branch, skills)

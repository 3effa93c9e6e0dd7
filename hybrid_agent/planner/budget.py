"""Token budgets: how long an answer of each kind may be, and how long a prompt may be.

A fixed ``max_tokens`` is wrong both ways: a strategy fits in a few hundred tokens, while a
failure analysis with findings, evidence and a narrative needs thousands, and a model on a CPU
spends seconds per hundred tokens it is allowed to ramble. So the completion budget of each
answer kind is derived from its schema: the size of a generously filled answer (strings at a
fair share of their bound, a few items per list), in tokens at ~2 characters each (JSON is
punctuation-heavy; byte-level vocabularies are worse than the usual 4 characters a token).
"""

from __future__ import annotations

from typing import Any

MIN_ANSWER_TOKENS = 256
MAX_ANSWER_TOKENS = 4096
CHARS_PER_TOKEN = 2.0  # for answers: JSON punctuation tokenises poorly
LIST_ITEMS = 4  # items counted in a top-level list (lists are bounded; answers use few)
STRING_CHARS = 200  # characters counted per string at most (narratives are cut there)
PROMPT_CHARS_PER_TOKEN = 3.0  # for prompts, until a server's error counts them: BPE on JSON


def answer_chars(schema: dict[str, Any], depth: int = 0) -> int:
    """The length in characters of a generously filled answer under ``schema`` (an answer
    model's own inlined schema, which keeps its string bounds and maps)."""
    if "anyOf" in schema:
        return max(answer_chars(branch, depth) for branch in schema["anyOf"])
    kind = schema.get("type")
    if kind == "object" and "properties" not in schema:  # a map: a few entries
        value = next(iter(schema.get("patternProperties", {}).values()), None)
        value = value or schema.get("additionalProperties")
        entry = 20 + (answer_chars(value, depth + 1) if isinstance(value, dict) else 8)
        return 2 + min(schema.get("maxProperties", LIST_ITEMS), _items(depth)) * entry
    if kind == "object":
        fields = schema.get("properties", {}).items()
        return 2 + sum(len(name) + 4 + answer_chars(sub, depth) for name, sub in fields)
    if kind == "array":
        items = min(schema.get("maxItems", LIST_ITEMS), _items(depth))
        return 2 + items * (answer_chars(schema.get("items", {}), depth + 1) + 1)
    if kind == "string":
        if "enum" in schema:
            return 2 + max(len(str(v)) for v in schema["enum"])
        return 2 + min(schema.get("maxLength", STRING_CHARS), STRING_CHARS)
    return 8  # a number, a boolean or null


def _items(depth: int) -> int:
    """Items counted in a list: a few at the top, one in a nested list (rules of conditions)."""
    return LIST_ITEMS if depth == 0 else 1


def answer_tokens(schema: dict[str, Any]) -> int:
    """``max_tokens`` for an answer under ``schema``: its filled size with a 50% margin."""
    tokens = int(1.5 * answer_chars(schema) / CHARS_PER_TOKEN)
    return max(MIN_ANSWER_TOKENS, min(MAX_ANSWER_TOKENS, tokens))

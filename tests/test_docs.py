"""docs/ARCHITECTURE.md and the code that cites it stay in step.

- No Python file cites the old design document outside the repository.
- Every "ARCHITECTURE.md rule N" cited in code is a numbered rule of the document.
- Every path in the document's module tree exists.
"""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "ARCHITECTURE.md"
CODE_DIRS = ("hybrid_agent", "api", "benchmarks", "tests")
# Spelled in pieces so that this file does not match itself.
OLD_DOC = re.compile("DES" + r"IGN(\.md|\s+rule)")
CITATION = re.compile(r"ARCHITECTURE\.md[\s#]+rule\s+(\d+)")
TREE_SECTION = "## 1. Packages and modules"
RULES_SECTION = "## 6. Rules that hold the parts together"


def _python_files() -> list[Path]:
    return sorted(p for d in CODE_DIRS for p in (ROOT / d).rglob("*.py"))


def _section(heading: str) -> str:
    text = DOC.read_text(encoding="utf-8")
    assert heading in text, f"{DOC.name} has no section {heading!r}"
    body = text.split(heading, 1)[1]
    return re.split(r"^## ", body, maxsplit=1, flags=re.MULTILINE)[0]


def _numbered_rules() -> list[int]:
    return [int(n) for n in re.findall(r"^(\d+)\. \*\*", _section(RULES_SECTION), re.MULTILINE)]


def _tree_paths() -> list[str]:
    """The paths of the first fenced block of the modules section, rebuilt from indentation
    (two spaces per level; the first word of a line is its name, a trailing / a folder)."""
    block = re.search(r"```[a-z]*\n(.*?)```", _section(TREE_SECTION), re.DOTALL)
    assert block is not None, "the modules section has no fenced tree"
    stack: list[str] = []
    paths = []
    for line in block.group(1).splitlines():
        if not line.strip():
            continue
        indent = len(line) - len(line.lstrip(" "))
        assert indent % 2 == 0, f"odd indentation in the tree: {line!r}"
        level = indent // 2
        assert level <= len(stack), f"tree line deeper than its parent: {line!r}"
        name = line.split()[0]
        del stack[level:]
        paths.append("/".join([*(s.rstrip("/") for s in stack), name]))
        if name.endswith("/"):
            stack.append(name)
    return paths


def test_no_python_file_cites_the_old_design_document() -> None:
    hits = [
        f"{path.relative_to(ROOT)}:{i}: {line.strip()}"
        for path in _python_files()
        for i, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1)
        if OLD_DOC.search(line)
    ]
    assert not hits, "cite docs/ARCHITECTURE.md instead:\n" + "\n".join(hits)


def test_the_rules_are_numbered_one_to_ten() -> None:
    assert _numbered_rules() == list(range(1, 11))


def test_every_rule_cited_in_code_exists() -> None:
    rules = set(_numbered_rules())
    cited: dict[int, list[str]] = {}
    for path in _python_files():
        for match in CITATION.finditer(path.read_text(encoding="utf-8")):
            cited.setdefault(int(match.group(1)), []).append(str(path.relative_to(ROOT)))
    assert cited, "no code cites a rule of docs/ARCHITECTURE.md (did the spelling change?)"
    missing = {n: where for n, where in cited.items() if n not in rules}
    assert not missing, f"rules cited in code but not in {DOC.name}: {missing}"


def test_every_path_in_the_module_tree_exists() -> None:
    paths = _tree_paths()
    assert len(paths) > 50, paths  # the tree was found and parsed
    missing = [p for p in paths if not (ROOT / p).exists()]
    assert not missing, f"paths in {DOC.name}'s tree that don't exist: {missing}"

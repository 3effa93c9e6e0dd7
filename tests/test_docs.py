"""The documentation stays true: docs/ARCHITECTURE.md and the code that cites it stay in step,
the README stays short and its examples run, the settings page is the code's, the site builds.

- No Python file cites the old design document outside the repository.
- Every "ARCHITECTURE.md rule N" cited in code is a numbered rule of the document.
- Every path in the document's module tree exists.
- README.md has at most 250 lines, and its relative links name files that exist.
- Every ```python block of README.md runs, in order, each in a fresh interpreter with a
  timeout, in one temporary working directory.
- docs/settings.md is what docs/gen_settings.py writes now (from hybrid_agent/config.py).
- `mkdocs build --strict` passes (skipped, naming the install command, without mkdocs).
"""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "ARCHITECTURE.md"
README = ROOT / "README.md"
README_MAX_LINES = 250
EXAMPLE_TIMEOUT_S = 240  # per block; the README's take seconds each
PYTHON_BLOCK = re.compile(r"^```python\n(.*?)^```", re.DOTALL | re.MULTILINE)
LINK = re.compile(r"\]\(([^)\s]+)\)")
SETTINGS_PAGE = ROOT / "docs" / "settings.md"
GEN_SETTINGS = ROOT / "docs" / "gen_settings.py"
MKDOCS_YML = ROOT / "mkdocs.yml"
INSTALL_DOCS = "make install (or .venv/bin/pip install -e '.[docs]')"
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


# --------------------------------------------------------------------------- README


def _readme_examples() -> list[tuple[int, str]]:
    """The README's ```python blocks, in order, with the line each starts on."""
    text = README.read_text(encoding="utf-8")
    return [(text.count("\n", 0, m.start()) + 1, m.group(1)) for m in PYTHON_BLOCK.finditer(text)]


def test_the_readme_is_at_most_250_lines() -> None:
    lines = len(README.read_text(encoding="utf-8").splitlines())
    assert lines <= README_MAX_LINES, (
        f"README.md has {lines} lines, more than {README_MAX_LINES}: move the detail to a page "
        "under docs/ (and into mkdocs.yml's nav)"
    )


def test_the_readme_links_name_files_that_exist() -> None:
    targets = LINK.findall(README.read_text(encoding="utf-8"))
    assert any(t.startswith("docs/") for t in targets), "the README links to no docs page"
    missing = [
        t
        for t in targets
        if not re.match(r"^[a-z]+:", t)
        and not t.startswith("#")
        and not (ROOT / t.split("#", 1)[0]).exists()
    ]
    assert not missing, f"README.md links to files that don't exist: {missing}"


def test_the_readme_python_examples_run(tmp_path: Path) -> None:
    examples = _readme_examples()
    assert len(examples) >= 2, "the README should show a DQN example and a hierarchy example"
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    failures = []
    for i, (line, code) in enumerate(examples, 1):
        script = tmp_path / f"readme_example_{i}.py"
        script.write_text(code, encoding="utf-8")
        where = f"README.md block {i} (line {line})"
        try:
            done = subprocess.run(
                [sys.executable, script.name],
                cwd=tmp_path,
                env=env,
                capture_output=True,
                text=True,
                timeout=EXAMPLE_TIMEOUT_S,
            )
        except subprocess.TimeoutExpired:
            failures.append(f"{where}: still running after {EXAMPLE_TIMEOUT_S} s")
            continue
        if done.returncode != 0:
            failures.append(f"{where} exited {done.returncode}:\n{done.stdout}{done.stderr}")
    assert not failures, "\n\n".join(failures)


# --------------------------------------------------------------------------- the site


def _gen_settings() -> ModuleType:
    spec = importlib.util.spec_from_file_location("gen_settings", GEN_SETTINGS)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_settings_page_is_generated_from_the_code() -> None:
    expected = _gen_settings().render()
    assert "HYBRID_AGENT_PLANNER__KIND" in expected and "HYBRID_AGENT_DATA_DIR" in expected
    current = SETTINGS_PAGE.read_text(encoding="utf-8")
    assert current == expected, (
        "docs/settings.md is out of date with hybrid_agent/config.py: run "
        "`.venv/bin/python docs/gen_settings.py` and commit the page"
    )


def test_the_site_builds_strictly(tmp_path: Path) -> None:
    for module in ("mkdocs", "material"):
        if importlib.util.find_spec(module) is None:
            pytest.skip(f"{module} is not installed: {INSTALL_DOCS}")
    command = [sys.executable, "-m", "mkdocs", "build", "--strict", "--config-file"]
    done = subprocess.run(
        [*command, str(MKDOCS_YML), "--site-dir", str(tmp_path / "site")],
        cwd=ROOT,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, f"mkdocs build --strict failed:\n{done.stdout}{done.stderr}"
    assert (tmp_path / "site" / "settings" / "index.html").is_file()

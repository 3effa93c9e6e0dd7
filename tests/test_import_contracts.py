"""Import direction (docs/ARCHITECTURE.md §2), as import contracts checked by import-linter.

The contracts are in ``pyproject.toml`` under ``[tool.importlinter]``; ``make lint`` runs
``lint-imports`` too. import-linter reads the source and imports nothing: an import inside a
function or under ``TYPE_CHECKING`` counts like any other. It does not see an import by name
(``importlib.import_module("...")``): the fresh-interpreter tests at the end check, by running
it, what importing the lower layers and building the CLI (which imports its commands by name)
actually loads.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
INSTALL = "import-linter is not installed: .venv/bin/pip install -e '.[dev]'"


def _config() -> dict[str, Any]:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]


def _contract(contract_id: str) -> dict[str, Any]:
    (contract,) = [c for c in _config()["contracts"] if c["id"] == contract_id]
    return contract


def test_import_contracts_are_kept() -> None:
    pytest.importorskip("importlinter", reason=INSTALL)
    run_cli = "import sys; from importlinter.cli import lint_imports_command as c; sys.exit(c())"
    out = subprocess.run(
        [sys.executable, "-c", run_cli, "--no-cache", "--no-logo"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env={**os.environ, "COLUMNS": "200", "NO_COLOR": "1"},  # chains unwrapped, no colour
        timeout=300,
    )
    if out.returncode != 0:
        report = f"lint-imports: broken import contracts\n{out.stdout}{out.stderr}"
        pytest.fail(report, pytrace=False)


def _top_level_modules() -> set[str]:
    package = ROOT / "hybrid_agent"
    return {
        f"hybrid_agent.{p.stem if p.is_file() else p.name}"
        for p in package.iterdir()
        if (p.suffix == ".py" and p.name != "__init__.py") or (p / "__init__.py").is_file()
    }


def test_the_contracts_name_every_module_they_should() -> None:
    """A new top-level module or command fails here until the contracts place it."""
    top = _top_level_modules()
    layered = {
        name.strip().strip("()")
        for layer in _contract("layers")["layers"]
        for name in layer.replace("|", ":").split(":")
    }
    assert sorted(top - layered) == [], "place these in a layer of the contract 'layers'"
    assert sorted(layered - top - {"api"}) == [], "the contract 'layers' names missing modules"

    others = top - {"hybrid_agent.contracts"}
    assert set(_contract("contracts")["forbidden_modules"]) == others | {"api"}

    # Commands are entry points: they live in hybrid_agent.commands, on the entry floor, so the
    # layers contract keeps the library from importing them.
    from hybrid_agent.cli import COMMANDS

    assert all(m.startswith("hybrid_agent.commands.") for m in COMMANDS.values()), COMMANDS
    assert not list((ROOT / "hybrid_agent").rglob("*_command.py"))

    # Imports under TYPE_CHECKING count, as a lazy import does.
    assert _config().get("exclude_type_checking_imports", False) is False


# --------------------------------------------------------------------------- what importing loads


def _loaded_after(statement: str) -> set[str]:
    code = f"import json, sys\n{statement}\nprint(json.dumps(sorted(sys.modules)))"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env
    )
    return set(json.loads(out.stdout.splitlines()[-1]))


# What the planner's LLM backend and the settings bring in: none of it below their layer.
BACKEND_MODULES = {"httpx", "pydantic_settings", "hybrid_agent.config", "hybrid_agent.planner.llm"}
# The web, database and plotting stacks: none of it in the parts and composition layers.
HEAVY_MODULES = {"fastapi", "starlette", "sqlalchemy", "alembic", "psycopg", "matplotlib", "httpx"}


@pytest.mark.parametrize(
    "statement",
    [
        "import hybrid_agent.executor",
        "import hybrid_agent.envs",
        "import hybrid_agent.planner",  # the lazy package: a backend loads when first named
        "import hybrid_agent.contracts",
        "import hybrid_agent.agent",  # with the rules planner, which it falls back to
        "import hybrid_agent.planning",
        "from hybrid_agent.planner import RulesPlanner",
    ],
)
def test_importing_lower_layers_loads_no_backend_web_or_database(statement: str) -> None:
    loaded = _loaded_after(statement)
    assert sorted(loaded & BACKEND_MODULES) == []
    assert sorted(loaded & HEAVY_MODULES) == []
    if "executor" in statement or "envs" in statement or "contracts" in statement:
        assert sorted(m for m in loaded if m.startswith("hybrid_agent.planner")) == []


def test_asking_for_the_planner_factory_loads_the_backends() -> None:
    """The other side of the lazy package: the names still resolve, and then load httpx."""
    loaded = _loaded_after("from hybrid_agent.planner import make_planner")
    assert {"httpx", "hybrid_agent.config", "hybrid_agent.planner.llm"} <= loaded


def test_building_the_cli_loads_no_web_layer() -> None:
    """``hybrid_agent.cli`` imports its commands by name, which import-linter does not see."""
    statement = (
        "import contextlib\n"
        "from hybrid_agent.cli import main\n"
        "with contextlib.suppress(SystemExit):\n"
        "    main(['--version'])"  # builds the parser: every command module is imported
    )
    loaded = _loaded_after(statement)
    assert "hybrid_agent.commands.train" in loaded  # the commands were imported
    assert sorted(m for m in loaded if m == "api" or m.startswith("api.")) == []
    assert sorted(loaded & {"fastapi", "starlette"}) == []


def test_importing_the_package_loads_no_torch() -> None:
    """``import hybrid_agent`` is light: its user-facing names load on first use (PEP 562)."""
    loaded = _loaded_after("import hybrid_agent")
    assert sorted(loaded & {"torch", "gymnasium", "numpy", "pydantic"}) == []
    assert sorted(m for m in loaded if m.startswith("hybrid_agent.")) == []


def test_the_package_names_resolve_on_first_use() -> None:
    loaded = _loaded_after(
        "from hybrid_agent import DQN, EnvSpec, HybridAgent, RulesPlanner, evaluate_policy, "
        "load_executor, make_env\n"
        "import hybrid_agent\n"
        "assert DQN.__module__ == 'hybrid_agent.executor.dqn', DQN\n"
        "assert set(hybrid_agent.__all__) <= set(dir(hybrid_agent))\n"
        "assert all(getattr(hybrid_agent, n) is not None for n in hybrid_agent.__all__)"
    )
    assert {"torch", "hybrid_agent.executor.dqn", "hybrid_agent.agent"} <= loaded
    assert sorted(loaded & HEAVY_MODULES) == []

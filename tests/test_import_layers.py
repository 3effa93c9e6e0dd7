"""Import direction: no module imports one of a higher layer (docs/ARCHITECTURE.md §2).

Every module of ``hybrid_agent/`` and ``api/`` is placed in a layer below, by name: a new module
fails :func:`test_every_module_has_a_layer` until it is placed. The check reads the source with
``ast`` and imports nothing; an import inside a function, under ``TYPE_CHECKING`` or by name (a
string that names a project module, as ``importlib.import_module`` takes) counts like any other.
The last tests check, in a fresh interpreter, what importing the lower layers actually loads.
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("hybrid_agent", "api")

# Lowest first; a module may import its own layer and the ones before it.
LAYERS: dict[str, tuple[str, ...]] = {
    "contracts": (
        "hybrid_agent",  # __version__ only
        "hybrid_agent.contracts",
        "hybrid_agent.contracts.analysis",
        "hybrid_agent.contracts.base",
        "hybrid_agent.contracts.checkpoint",
        "hybrid_agent.contracts.curriculum",
        "hybrid_agent.contracts.episode",
        "hybrid_agent.contracts.inputs",
        "hybrid_agent.contracts.options",
        "hybrid_agent.contracts.planner",
        "hybrid_agent.contracts.report",
        "hybrid_agent.contracts.reward",
        "hybrid_agent.contracts.strategy",
    ),
    "parts": (
        "hybrid_agent.config",  # the settings: read by planner backends and the store
        "hybrid_agent.envs",
        "hybrid_agent.envs.action_subset",
        "hybrid_agent.envs.describers",
        "hybrid_agent.envs.factory",
        "hybrid_agent.envs.families",
        "hybrid_agent.envs.fire_reset",
        "hybrid_agent.envs.life_loss",
        "hybrid_agent.envs.lookahead",
        "hybrid_agent.envs.overrides",
        "hybrid_agent.envs.registration",
        "hybrid_agent.envs.shaping",
        "hybrid_agent.executor",
        "hybrid_agent.executor.batching",
        "hybrid_agent.executor.checkpoint",
        "hybrid_agent.executor.config",
        "hybrid_agent.executor.dqn",
        "hybrid_agent.executor.evaluation",
        "hybrid_agent.executor.executor",
        "hybrid_agent.executor.exploration",
        "hybrid_agent.executor.metrics",
        "hybrid_agent.executor.networks",
        "hybrid_agent.executor.replay",
        "hybrid_agent.executor.strategist",
        "hybrid_agent.executor.update",
        "hybrid_agent.executor.value_transform",
        "hybrid_agent.planner",
        "hybrid_agent.planner.budget",
        "hybrid_agent.planner.cache",
        "hybrid_agent.planner.checks",
        "hybrid_agent.planner.dialects",
        "hybrid_agent.planner.factory",
        "hybrid_agent.planner.narrow",
        "hybrid_agent.planner.llm",
        "hybrid_agent.planner.probe",
        "hybrid_agent.planner.prompts",
        "hybrid_agent.planner.rules",
        "hybrid_agent.planner.wire",
        "hybrid_agent.store",
        "hybrid_agent.store.analyses",
        "hybrid_agent.store.artifacts",
        "hybrid_agent.store.db",
        "hybrid_agent.store.episodes",
        "hybrid_agent.store.errors",
        "hybrid_agent.store.instances",
        "hybrid_agent.store.jobs",
        "hybrid_agent.store.migrations",
        "hybrid_agent.store.migrations.env",
        "hybrid_agent.store.migrations.versions",
        "hybrid_agent.store.migrations.versions.0001_initial",
        "hybrid_agent.store.migrations.versions.0002_instances",
        "hybrid_agent.store.migrations.versions.0003_episode_lookahead",
        "hybrid_agent.store.rows",
        "hybrid_agent.store.models_registry",
        "hybrid_agent.video",  # GIF encoding; asks envs only for the env family
    ),
    "composition": (
        "hybrid_agent.agent",
        "hybrid_agent.planning",
        "hybrid_agent.analysis",
        "hybrid_agent.analysis.detectors",
        "hybrid_agent.analysis.digest",
        "hybrid_agent.analysis.plots",
        "hybrid_agent.analysis.render_html",
        "hybrid_agent.analysis.render_markdown",
        "hybrid_agent.analysis.report",
        "hybrid_agent.analysis.service",
    ),
    "training/serving": (
        "hybrid_agent.training",
        "hybrid_agent.training.curriculum",
        "hybrid_agent.training.local_backend",
        "hybrid_agent.training.progress",
        "hybrid_agent.training.ray_backend",
        "hybrid_agent.training.revise",
        "hybrid_agent.training.ship",
        "hybrid_agent.training.spec",
        "hybrid_agent.training.strategist",
        "hybrid_agent.training.supervisor",
        "hybrid_agent.training.trainee",
        "hybrid_agent.training.worker",
        "hybrid_agent.serving",
        "hybrid_agent.serving.agents",
        "hybrid_agent.serving.episodes",
        "hybrid_agent.serving.executors",
        "hybrid_agent.serving.sessions",
    ),
    "entry": (
        "hybrid_agent.__main__",
        "hybrid_agent.cli",
        "hybrid_agent.planner.check_command",
        "hybrid_agent.analysis.analyze_command",
        "hybrid_agent.training.job_command",
        "hybrid_agent.training.play_command",
        "hybrid_agent.training.train_command",
        "api",
        "api.app",
        "api.auth",
        "api.cli",
        "api.console",
        "api.deps",
        "api.errors",
        "api.metrics",
        "api.middleware",
        "api.params",
        "api.routers",
        "api.routers.analyses",
        "api.routers.episodes",
        "api.routers.jobs",
        "api.routers.models",
        "api.routers.sessions",
        "api.routers.system",
        "api.schemas",
        "api.server",
        "api.validation",
    ),
}
LAYER_NAMES = list(LAYERS)
LAYER_OF = {module: i for i, modules in enumerate(LAYERS.values()) for module in modules}

# Upward imports that are known and scheduled to go; each must still occur (see
# test_each_allowance_is_still_needed), so the entry goes when its import does.
ALLOWED: dict[tuple[str, str], str] = {}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def project_modules() -> dict[str, Path]:
    return {
        module_name(path): path
        for package in PACKAGES
        for path in sorted((ROOT / package).rglob("*.py"))
    }


def _in_project(name: str) -> bool:
    return any(name == p or name.startswith(p + ".") for p in PACKAGES)


def _owner(name: str, known: set[str]) -> str:
    """The module an imported name lives in: the longest known prefix (``a.b.c`` -> ``a.b``)."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        candidate = ".".join(parts[:n])
        if candidate in known:
            return candidate
    return name


def imports_of(
    module: str, source: str, known: set[str], *, is_package: bool = False
) -> list[tuple[str, int]]:
    """``(imported project module, line)`` for every import anywhere in ``source``."""
    package = module if is_package else module.rpartition(".")[0]
    found: list[tuple[str, int]] = []
    for node in ast.walk(ast.parse(source)):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*anchor, *([base] if base else [])])
            # `from a import b` imports module a.b when there is one, else a name of a.
            names = [
                f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names
            ]
        elif isinstance(node, ast.Constant) and node.value in known:  # imported by name
            names = [str(node.value)]
        found += [(_owner(n, known), node.lineno) for n in names if _in_project(n)]
    return found


def all_imports() -> list[tuple[str, str, int]]:
    modules = project_modules()
    known = set(modules)
    return [
        (module, target, line)
        for module, path in modules.items()
        for target, line in imports_of(
            module, path.read_text(), known, is_package=path.name == "__init__.py"
        )
        if target != module
    ]


def upward(edges: list[tuple[str, str, int]]) -> list[tuple[str, str, int]]:
    return [
        (m, t, line)
        for m, t, line in edges
        if m in LAYER_OF and t in LAYER_OF and LAYER_OF[t] > LAYER_OF[m]
    ]


def test_every_module_has_a_layer() -> None:
    modules = set(project_modules())
    unplaced = sorted(modules - set(LAYER_OF))
    stale = sorted(set(LAYER_OF) - modules)
    assert unplaced == [], f"place these modules in a layer of LAYERS: {unplaced}"
    assert stale == [], f"LAYERS names modules that no longer exist: {stale}"
    placed_twice = [m for m in LAYER_OF if sum(m in ms for ms in LAYERS.values()) > 1]
    assert placed_twice == []


def test_every_import_names_an_existing_module() -> None:
    unknown = [(m, t, line) for m, t, line in all_imports() if t not in LAYER_OF]
    assert unknown == []


def test_no_module_imports_a_higher_layer() -> None:
    violations = [
        f"{m} ({LAYER_NAMES[LAYER_OF[m]]}) imports {t} ({LAYER_NAMES[LAYER_OF[t]]}), line {line}"
        for m, t, line in upward(all_imports())
        if (m, t) not in ALLOWED
    ]
    assert not violations, "lower layers import higher ones:\n" + "\n".join(violations)


def test_each_allowance_is_still_needed() -> None:
    still = {(m, t) for m, t, _ in upward(all_imports())}
    assert sorted(set(ALLOWED) - still) == [], "remove these from ALLOWED: they no longer occur"


def test_contracts_import_nothing_else_of_the_project() -> None:
    outside = [
        (m, t, line)
        for m, t, line in all_imports()
        if m.startswith("hybrid_agent.contracts")
        and not (t == "hybrid_agent.contracts" or t.startswith("hybrid_agent.contracts."))
    ]
    assert outside == []


def test_the_walk_finds_lazy_relative_and_by_name_imports() -> None:
    """The checker itself: each kind of import in this source must be found."""
    known = {"hybrid_agent", "hybrid_agent.envs", "hybrid_agent.envs.factory", "api", "api.app"}
    source = (
        "import os\n"
        "from . import factory\n"  # relative, inside the package hybrid_agent.envs
        "def f():\n"
        "    from hybrid_agent.envs.factory import make_env\n"  # lazy, a name of a module
        "    return importlib.import_module('api.app')\n"  # by name
        "if TYPE_CHECKING:\n"
        "    import hybrid_agent\n"
    )
    found = imports_of("hybrid_agent.envs", source, known, is_package=True)
    assert sorted(found) == [
        ("api.app", 5),
        ("hybrid_agent", 7),
        ("hybrid_agent.envs.factory", 2),
        ("hybrid_agent.envs.factory", 4),
    ]
    edges = [("hybrid_agent.envs", t, line) for t, line in found]
    assert [(m, t) for m, t, _ in upward(edges)] == [("hybrid_agent.envs", "api.app")]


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


@pytest.mark.parametrize(
    "statement",
    [
        "import hybrid_agent.executor",
        "import hybrid_agent.envs",
        "import hybrid_agent.contracts",
        "import hybrid_agent.agent",  # with the rules planner, which it falls back to
        "import hybrid_agent.planning",
        "from hybrid_agent.planner import RulesPlanner",
    ],
)
def test_importing_lower_layers_loads_no_llm_backend_or_settings(statement: str) -> None:
    loaded = _loaded_after(statement)
    assert sorted(loaded & BACKEND_MODULES) == []
    if "executor" in statement or "envs" in statement or "contracts" in statement:
        assert sorted(m for m in loaded if m.startswith("hybrid_agent.planner")) == []


def test_asking_for_the_planner_factory_loads_the_backends() -> None:
    """The other side of the lazy package: the names still resolve, and then load httpx."""
    loaded = _loaded_after("from hybrid_agent.planner import make_planner")
    assert {"httpx", "hybrid_agent.config", "hybrid_agent.planner.llm"} <= loaded

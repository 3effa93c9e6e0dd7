"""hybrid_agent: a DQN executor acting every step, a pluggable planner consulted every N steps.

The names a user starts from load on first use (PEP 562), so ``import hybrid_agent`` stays
light (no torch, no Gymnasium)::

    from hybrid_agent import DQN, HybridAgent, RulesPlanner, evaluate_policy, make_env

They are imported by name (``importlib``): the root package is no floor of the import
contracts (pyproject.toml), and the lower floors import ``__version__`` from it, so a plain
import here would read as the executor importing the agent. ``__init__.pyi`` types them.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

# Each exported name -> the module that defines it.
_EXPORTS = {
    "DQN": "hybrid_agent.executor.dqn",
    "DQNConfig": "hybrid_agent.executor.config",
    "EnvSpec": "hybrid_agent.envs.factory",
    "Executor": "hybrid_agent.executor.executor",
    "HybridAgent": "hybrid_agent.agent",
    "RulesPlanner": "hybrid_agent.planner.rules",
    "evaluate_policy": "hybrid_agent.executor.evaluation",
    "get_preset": "hybrid_agent.executor.config",
    "load_executor": "hybrid_agent.executor.checkpoint",
    "make_env": "hybrid_agent.envs.factory",
}

__all__ = ["__version__", *sorted(_EXPORTS)]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'hybrid_agent' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS})

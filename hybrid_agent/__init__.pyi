# The types of hybrid_agent/__init__.py's lazy names (PEP 562 there; see its docstring).
from hybrid_agent.agent import HybridAgent as HybridAgent
from hybrid_agent.envs.factory import EnvSpec as EnvSpec
from hybrid_agent.envs.factory import make_env as make_env
from hybrid_agent.executor.checkpoint import load_executor as load_executor
from hybrid_agent.executor.config import DQNConfig as DQNConfig
from hybrid_agent.executor.config import get_preset as get_preset
from hybrid_agent.executor.dqn import DQN as DQN
from hybrid_agent.executor.evaluation import evaluate_policy as evaluate_policy
from hybrid_agent.executor.executor import Executor as Executor
from hybrid_agent.planner.rules import RulesPlanner as RulesPlanner

__version__: str
__all__: list[str]

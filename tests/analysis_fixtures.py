"""Real Video Pinball episodes for the analysis tests, played by the agent loop."""

from __future__ import annotations

import torch

from hybrid_agent.agent import HybridAgent
from hybrid_agent.contracts import Cadence, EpisodeRecord
from hybrid_agent.envs import action_names, make_env
from hybrid_agent.executor import Executor, build_q_network, get_preset
from hybrid_agent.planner.rules import RulesPlanner

VP = "ALE/VideoPinball-v5"


def pinball_episode(seed: int, *, explore: float | None, max_steps: int = 1500) -> EpisodeRecord:
    """A real Video Pinball episode from the agent loop: an untrained executor (fixed weights)
    with the rules planner in sync mode; ``explore=1.0`` makes it a random agent."""
    env = make_env(VP, seed=seed)
    names = action_names(env)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        network = build_q_network(get_preset("videopinball"), (4, 84, 84), len(names)).eval()
    agent = HybridAgent(
        executor=Executor(networks={"default": network}, action_names=names, seed=seed),
        env_id=VP,
        planner=RulesPlanner(),
        cadence=Cadence(mode="sync"),
        explore=explore,
    )
    try:
        return agent.run_episode(env, seed=seed, max_steps=max_steps, untrained=True)
    finally:
        env.close()

"""The hierarchy: the shipped Video Pinball executor directed by the rules planner.

    python examples/pinball_hierarchy.py

One episode of at most 300 agent steps (1,200 frames); prints the raw game score and when the
planner changed the strategy.
"""

from importlib import resources

from hybrid_agent import HybridAgent, RulesPlanner, load_executor, make_env
from hybrid_agent.contracts import Cadence

# The model ships inside the package (hybrid_agent/assets/models/videopinball-dqn).
MODEL = resources.files("hybrid_agent") / "assets" / "models" / "videopinball-dqn"

executor, meta = load_executor(str(MODEL))
agent = HybridAgent(
    executor=executor,
    env_id=meta.env_id,
    planner=RulesPlanner(),
    cadence=Cadence(every_n=100),  # the planner is asked every 100 steps
    executor_guided_by=meta.guided_by,
)
env = make_env(meta.env_id, **meta.env_overrides)  # as trained: without the nudge actions
record = agent.run_episode(env, seed=0, max_steps=300)
print(f"return {record.raw_return:.0f} over {record.length} steps")
for change in record.strategies:
    strategy = change.strategy
    print(
        f"step {change.step} ({change.source}): {len(strategy.rules)} rules, "
        f"bias {strategy.action_bias or {}}: {strategy.rationale}"
    )

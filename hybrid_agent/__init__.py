"""hybrid_agent: a DQN executor acting every step, a pluggable planner consulted every N steps."""

__version__ = "0.1.0"

"""The store: SQL metadata through SQLAlchemy 2 (Alembic migrations), arrays and videos as files.

Open it with ``open_store(settings)``; repositories take the :class:`Store`::

    store = open_store(get_settings())
    EpisodeRepository(store).load_record(episode_id)
    ModelRegistry(store).get("cartpole-dqn")
"""

from hybrid_agent.store.artifacts import Artifacts, read_npz, write_npz
from hybrid_agent.store.db import Store, migrate, open_store
from hybrid_agent.store.episodes import EpisodeRepository, VideoFile
from hybrid_agent.store.instances import InstanceRepository
from hybrid_agent.store.models_registry import ModelRegistry
from hybrid_agent.store.rows import (
    AnalysisRow,
    Base,
    EpisodeRow,
    InstanceRow,
    JobEventRow,
    JobRow,
    ModelRow,
    PlannerCallRow,
    StrategyChangeRow,
    is_id,
    new_id,
    utcnow,
)

__all__ = [
    "AnalysisRow",
    "Artifacts",
    "Base",
    "EpisodeRepository",
    "EpisodeRow",
    "InstanceRepository",
    "InstanceRow",
    "JobEventRow",
    "JobRow",
    "ModelRegistry",
    "ModelRow",
    "PlannerCallRow",
    "Store",
    "StrategyChangeRow",
    "VideoFile",
    "is_id",
    "migrate",
    "new_id",
    "open_store",
    "read_npz",
    "utcnow",
    "write_npz",
]

"""Migration scripts, one per schema change, applied in order by ``alembic upgrade head``."""

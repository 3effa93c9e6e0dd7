"""ServiceRuntime (hybrid_agent/serving/runtime.py): the service's background work starts and
stops as one, without the web layer; a start recovers what a crashed run left behind; stop is
idempotent; a start that fails leaves nothing running."""

from __future__ import annotations

import logging
import os
import sqlite3
import subprocess
import sys
import textwrap
import threading
from collections.abc import Iterator
from datetime import timedelta
from pathlib import Path

import pytest
from sqlalchemy import exc as sa
from waiting import wait_for

from hybrid_agent.config import Settings, get_settings
from hybrid_agent.serving import ServiceRuntime
from hybrid_agent.serving import runtime as runtime_module
from hybrid_agent.store import EpisodeRepository, InstanceRepository, Store, open_store, utcnow
from hybrid_agent.training.supervisor import SupervisorOptions

ROOT = Path(__file__).resolve().parent.parent
FAST_JOBS = SupervisorOptions(poll_s=0.1, stale_after_s=3600.0, stop_grace_s=5.0)
EPISODE = {"env_id": "CartPole-v1", "planner": "rules", "planner_mode": "sync", "every_n": 10}
BLOCK_WEB = textwrap.dedent(
    """
    import sys
    from importlib.abc import MetaPathFinder

    BLOCKED = ("fastapi", "starlette", "api", "prometheus_client")

    class Block(MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in BLOCKED:
                raise ImportError(f"{name} is blocked in this test")
            return None

    sys.meta_path.insert(0, Block())
    """
)


def _run(script: str, settings: Settings, tmp_path: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "tests")])}
    env.setdefault("OMP_NUM_THREADS", "1")
    return subprocess.run(
        [
            sys.executable,
            "-c",
            BLOCK_WEB + textwrap.dedent(script),
            str(settings.data_dir),
            settings.sqlalchemy_url,
        ],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def _new_threads(before: set[threading.Thread]) -> list[str]:
    return sorted(t.name for t in set(threading.enumerate()) - before if t.is_alive())


def _lease_holders(settings: Settings) -> set[str]:
    store = open_store(settings)
    try:
        return InstanceRepository(store).alive(lease_s=settings.instance_lease_s)
    finally:
        store.close()


@pytest.fixture
def runtime(settings: Settings) -> Iterator[ServiceRuntime]:
    rt = ServiceRuntime(settings, session_ttl_s=60.0, job_options=FAST_JOBS)
    yield rt
    rt.stop()


def test_it_starts_and_stops_with_the_web_layer_unimportable(
    settings: Settings, tmp_path: Path
) -> None:
    result = _run(
        """
        import threading
        from hybrid_agent.config import get_settings
        from hybrid_agent.serving import ServiceRuntime

        settings = get_settings(data_dir=sys.argv[1], database_url=sys.argv[2], torch_threads=1)
        before = set(threading.enumerate())
        runtime = ServiceRuntime(settings, session_ttl_s=60.0)
        runtime.start()
        names = {t.name for t in threading.enumerate()}
        assert {"service-lease", "session-expiry", "job-supervisor"} <= names, names
        model = runtime.executors.resolve("CartPole-v1", None)
        session = runtime.sessions.open(
            model=model, options=None, client_env=False, seed=0, explore=None
        )
        assert session.step().reward == 1.0
        runtime.stop()
        runtime.stop()
        assert len(runtime.sessions) == 0
        left = [t.name for t in set(threading.enumerate()) - before if t.is_alive()]
        assert not left, left
        web = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
        assert not web, web
        print("ran without the web layer")
        """,
        settings,
        tmp_path,
    )
    assert result.returncode == 0, result.stderr[-4000:]
    assert "ran without the web layer" in result.stdout


def test_its_parts_are_up_while_it_runs_and_gone_after(
    settings: Settings, runtime: ServiceRuntime
) -> None:
    with pytest.raises(RuntimeError, match="not started"):
        runtime.store  # noqa: B018
    before = set(threading.enumerate())
    runtime.start()
    assert runtime.started
    assert (runtime.act_batcher is not None) == (settings.act_batch_max > 1)
    assert runtime.owner in _lease_holders(settings)
    assert "cartpole-dqn" in runtime.models_registered and runtime.models_skipped == []
    assert runtime.executors.resolve("CartPole-v1", None).name == "cartpole-dqn"
    assert runtime.jobs.options is FAST_JOBS
    assert runtime.runner.owner == runtime.owner
    assert set(_new_threads(before)) >= {"service-lease", "session-expiry", "job-supervisor"}
    with pytest.raises(RuntimeError, match="starts once"):
        runtime.start()

    runtime.stop()
    assert not runtime.started
    assert _new_threads(before) == []
    assert runtime.owner not in _lease_holders(settings)  # left at a clean stop
    runtime.stop()  # a second stop does nothing
    with pytest.raises(RuntimeError, match="starts once"):
        runtime.start()


def test_a_stop_before_any_start_is_harmless(settings: Settings) -> None:
    before = set(threading.enumerate())
    rt = ServiceRuntime(settings)
    rt.stop()
    rt.stop()
    assert _new_threads(before) == []


def test_a_start_after_a_crash_fails_the_episode_it_left_behind(
    settings: Settings, tmp_path: Path
) -> None:
    result = _run(
        f"""
        import os
        from hybrid_agent.config import get_settings
        from hybrid_agent.serving import ServiceRuntime
        from hybrid_agent.store import EpisodeRepository

        settings = get_settings(data_dir=sys.argv[1], database_url=sys.argv[2], torch_threads=1)
        runtime = ServiceRuntime(settings)
        runtime.start()
        repo = EpisodeRepository(runtime.store)
        row = repo.create(owner=runtime.owner, **{EPISODE!r})
        repo.mark_running(row.id)
        print(runtime.owner, row.id, flush=True)
        os._exit(3)  # killed: no stop, its lease still current
        """,
        settings,
        tmp_path,
    )
    assert result.returncode == 3, result.stderr[-4000:]
    owner, episode_id = result.stdout.split()
    assert owner in _lease_holders(settings)

    with ServiceRuntime(settings, job_options=FAST_JOBS) as rt:
        row = EpisodeRepository(rt.store).get(episode_id)
        assert row is not None and row.status == "failed", row and row.status
        assert "interrupted" in (row.error or "")


def test_the_lease_thread_fails_episodes_of_an_instance_whose_lease_ran_out(
    settings: Settings, runtime: ServiceRuntime
) -> None:
    runtime.start()
    lost = "container-1a2b:7:0a0a0a0a"  # another host: only its lease tells it is gone
    InstanceRepository(runtime.store).beat(lost, now=utcnow() - timedelta(hours=1))
    repo = EpisodeRepository(runtime.store)
    theirs, mine = repo.create(owner=lost, **EPISODE), repo.create(owner=runtime.owner, **EPISODE)
    runtime.renew_lease()

    def status(episode_id: str) -> str:
        row = repo.get(episode_id)
        assert row is not None
        return row.status

    assert (status(theirs.id), status(mine.id)) == ("failed", "queued")


def test_a_renewal_while_the_store_is_unavailable_logs_one_line(
    runtime: ServiceRuntime, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    runtime.start()

    def locked(*args: object, **kwargs: object) -> None:
        raise sa.OperationalError("UPDATE", {}, sqlite3.OperationalError("database is locked"))

    monkeypatch.setattr(InstanceRepository, "beat", locked)
    with caplog.at_level(logging.WARNING, logger=runtime_module.__name__):
        runtime.renew_lease()
        runtime.renew_lease()
    lines = [r for r in caplog.records if r.name == runtime_module.__name__]
    assert len(lines) == 2 and all(r.exc_info is None for r in lines)
    assert "store unavailable" in lines[0].getMessage()
    assert "database is locked" in lines[0].getMessage()


def test_idle_sessions_are_closed_and_counted(settings: Settings) -> None:
    counts: list[int] = []
    with ServiceRuntime(
        settings, session_ttl_s=0.2, job_options=FAST_JOBS, on_sessions=counts.append
    ) as rt:
        model = rt.executors.resolve("CartPole-v1", None)
        rt.sessions.open(model=model, options=None, client_env=False, seed=0, explore=None)
        wait_for(lambda: list(counts), lambda c: c == [0], "the idle session closed")
        assert len(rt.sessions) == 0


def _failing_settings(tmp_path: Path) -> Settings:
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    return get_settings(
        data_dir=tmp_path / "data",
        torch_threads=1,
        database_url=f"sqlite:///{blocker / 'hybrid_agent.db'}",  # a path under a file
    )


def test_a_start_on_an_unwritable_database_path_leaves_nothing_running(tmp_path: Path) -> None:
    before = set(threading.enumerate())
    rt = ServiceRuntime(_failing_settings(tmp_path))
    with pytest.raises((OSError, sa.DBAPIError)):
        rt.start()
    assert not rt.started and _new_threads(before) == []
    rt.stop()  # harmless after a failed start
    with pytest.raises(RuntimeError, match="starts once"):
        rt.start()


def test_a_start_that_fails_halfway_stops_what_it_had_started(
    settings: Settings, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The supervisor comes last: by then the lease is taken and the batcher's thread runs."""

    class Broken:
        def __init__(self, **kwargs: object) -> None:
            raise OSError("no job backend here")

    monkeypatch.setattr(runtime_module, "JobSupervisor", Broken)
    batched = settings.model_copy(update={"act_batch_max": 4})  # the batcher has a thread
    before = set(threading.enumerate())
    rt = ServiceRuntime(batched)
    with pytest.raises(OSError, match="no job backend"):
        rt.start()
    assert _new_threads(before) == []
    assert rt.act_batcher is not None  # it was started, and closed again
    assert rt.owner not in _lease_holders(settings)
    assert isinstance(rt.store, Store)  # the parts it built stay readable (the store closed)
    rt.stop()

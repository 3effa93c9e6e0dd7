"""Runs accepted episodes on a small thread pool, never on the event loop.

At most ``settings.max_queued_episodes`` episodes are unfinished (queued or running) at once:
once :meth:`EpisodeRunner.full`, the API answers 429. :meth:`EpisodeRunner.cancel`
drops a queued episode or stops a running one at its next step (stored as ``cancelled``).

An episode is CPU-bound Python plus torch (which releases the GIL), so a couple of threads
keep the HTTP side responsive. Stopping the runner makes running episodes end at their next
step (stored as failed, "service stopped") and fails the queued ones, so nothing is left
``queued`` or ``running`` by a clean shutdown.
"""

from __future__ import annotations

import logging
import threading
from concurrent.futures import ThreadPoolExecutor

from api.executors import ExecutorCache
from api.metrics import Metrics
from api.schemas import EpisodeCreate
from hybrid_agent.agent import HybridAgent
from hybrid_agent.config import Settings
from hybrid_agent.envs import describer_for, make_env
from hybrid_agent.planner import make_planner
from hybrid_agent.store import EpisodeRepository, Store, VideoFile
from hybrid_agent.video import encode_gif, frame_ms

log = logging.getLogger(__name__)
VIDEO_NAME = "video.gif"


class NotRunHereError(RuntimeError):
    """The episode is not one this runner runs (it finished, or another instance has it)."""


class EpisodeRunner:
    def __init__(
        self,
        *,
        store: Store,
        settings: Settings,
        executors: ExecutorCache,
        metrics: Metrics,
        owner: str,
        workers: int = 2,
    ) -> None:
        self.repo = EpisodeRepository(store)
        self.settings = settings
        self.executors = executors
        self.metrics = metrics
        self.owner = owner
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="episode")
        self._stopping = threading.Event()
        self._lock = threading.Lock()
        self._unfinished: set[str] = set()
        self._started: set[str] = set()
        self._cancelled: set[str] = set()

    @property
    def max_unfinished(self) -> int:
        return self.settings.max_queued_episodes

    def full(self) -> bool:
        """Whether as many episodes as allowed are unfinished (checked before accepting one;
        concurrent requests may overshoot by a few)."""
        with self._lock:
            return len(self._unfinished) >= self.max_unfinished

    def submit(self, episode_id: str, spec: EpisodeCreate, seed: int) -> None:
        with self._lock:
            self._unfinished.add(episode_id)
        self._pool.submit(self._run, episode_id, spec, seed)

    def cancel(self, episode_id: str) -> None:
        """A queued episode is cancelled now; a running one stops at its next step."""
        with self._lock:
            if episode_id not in self._unfinished:
                raise NotRunHereError(episode_id)
            self._cancelled.add(episode_id)
            started = episode_id in self._started
        if not started:
            self.repo.cancel(episode_id)

    def stop(self) -> None:
        self._stopping.set()
        self._pool.shutdown(wait=True, cancel_futures=True)
        with self._lock:
            left = sorted(self._unfinished)
            self._unfinished.clear()
        for episode_id in left:
            self.repo.fail(episode_id, "service stopped before the episode ran")

    def _run(self, episode_id: str, spec: EpisodeCreate, seed: int) -> None:
        status = "failed"
        with self._lock:
            skip = episode_id in self._cancelled  # cancelled while queued: already stored
            if skip:
                self._unfinished.discard(episode_id)
                self._cancelled.discard(episode_id)
            else:
                self._started.add(episode_id)
        if skip:
            self.metrics.episodes.labels("cancelled").inc()
            return
        try:
            self.repo.mark_running(episode_id)
            self._play(episode_id, spec, seed)
            status = "succeeded"
        except Exception as e:
            if episode_id in self._cancelled and not self._stopping.is_set():
                status = "cancelled"
                self.repo.cancel(episode_id)
            else:
                if not self._stopping.is_set():
                    log.exception("episode %s failed", episode_id)
                self.repo.fail(episode_id, f"{type(e).__name__}: {e}")
        finally:
            with self._lock:
                self._unfinished.discard(episode_id)
                self._started.discard(episode_id)
                self._cancelled.discard(episode_id)
            self.metrics.episodes.labels(status).inc()

    def _should_stop(self, episode_id: str) -> bool:
        return self._stopping.is_set() or episode_id in self._cancelled

    def _play(self, episode_id: str, spec: EpisodeCreate, seed: int) -> None:
        resolved = self.executors.resolve(spec.env_id, spec.model)
        planner_settings = self.settings.planner
        options = spec.planner
        planner = (
            make_planner(
                planner_settings, kind=options.kind, cache_dir=self.settings.planner_cache_dir
            )
            if options is not None
            else None
        )
        env = make_env(
            spec.env_id,
            seed=seed,
            render_mode="rgb_array" if spec.record_video else None,
            **resolved.env_overrides,
        )
        try:
            agent = HybridAgent(
                executor=resolved.executor(seed=seed),
                planner=planner,
                env_id=spec.env_id,
                action_names=resolved.action_names,
                describer=describer_for(spec.env_id),
                every_n=(options.every_n if options else None) or planner_settings.every_n,
                mode=options.mode if options else "async",
                deadline_s=(options.deadline_s if options else None) or planner_settings.deadline_s,
                explore=spec.epsilon,
                on_call=self.metrics.count_planner_call,
            )
            record = agent.run_episode(
                env,
                seed=seed,
                max_steps=spec.max_steps,
                record_frames=spec.record_video,
                model=resolved.name,
                untrained=resolved.untrained,
                should_stop=lambda: self._should_stop(episode_id),
            )
        finally:
            env.close()
            close = getattr(planner, "close", None)
            if close is not None:
                close()
        video = None
        if record.frames:
            delay = frame_ms(spec.env_id, record.length, len(record.frames))
            video = VideoFile(VIDEO_NAME, encode_gif(record.frames, delay_ms=delay))
        self.repo.complete(episode_id, record, video=video)

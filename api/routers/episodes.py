"""``/v1/episodes``: run an episode in the service, list and read what episodes left behind."""

from __future__ import annotations

import secrets
from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, Query, Response
from fastapi.responses import FileResponse

from api.deps import EpisodesDep, ExecutorsDep, RunnerDep
from api.errors import ProblemError, not_found, problem_responses, unprocessable
from api.params import LIST_DEFAULT, PAGE_DEFAULT, EpisodeId, ListLimit, Offset, PageLimit
from api.schemas import (
    EpisodeCreate,
    EpisodeList,
    EpisodePublic,
    EpisodeStatus,
    EpisodeSteps,
    PlannerCallList,
    StrategyChangePublic,
    StrategyTimeline,
)
from api.validation import MAX_INDEX, check_env_id, check_video_support
from hybrid_agent.contracts import PlannerKind
from hybrid_agent.serving import ModelError, NotRunHereError
from hybrid_agent.store import EpisodeRepository, EpisodeRow, is_id
from hybrid_agent.video import MEDIA_TYPES

router = APIRouter(prefix="/v1/episodes", tags=["episodes"])
RETRY_AFTER_S = "5"


def _row(episodes: EpisodeRepository, episode_id: str) -> EpisodeRow:
    row = episodes.get(episode_id) if is_id(episode_id) else None
    if row is None:
        raise not_found("episode", episode_id)
    return row


def _succeeded(episodes: EpisodeRepository, episode_id: str) -> EpisodeRow:
    row = _row(episodes, episode_id)
    if row.status != "succeeded":
        raise ProblemError(
            409,
            f"episode {episode_id} is {row.status}; its steps exist once it has succeeded",
            kind="episode-not-finished",
        )
    return row


@router.post(
    "",
    name="create_episode",
    status_code=202,
    response_model=EpisodePublic,
    responses=problem_responses(422, 429),
)
def create_episode(
    body: EpisodeCreate,
    response: Response,
    runner: RunnerDep,
    executors: ExecutorsDep,
) -> EpisodePublic:
    """Accept an episode and run it in a worker; poll ``links.self`` until it has finished."""
    check_env_id(body.env_id)
    if body.record_video:
        check_video_support(body.env_id)
    try:
        resolved = executors.resolve(body.env_id, body.model)
    except ModelError as e:
        raise unprocessable("body.model", str(e), "unknown_model") from None
    seed = body.seed if body.seed is not None else secrets.randbelow(2**31)
    if runner.full():
        raise ProblemError(
            429,
            f"{runner.max_unfinished} episodes are queued or running, the most this service "
            "accepts; retry later",
            kind="too-many-episodes",
            headers={"Retry-After": RETRY_AFTER_S},
        )
    row = runner.accept(body, model=resolved, seed=seed, spec=body.model_dump(mode="json"))
    response.headers["Location"] = f"/v1/episodes/{row.id}"
    return EpisodePublic.from_row(row)


@router.post(
    "/{episode_id}/cancel",
    name="cancel_episode",
    status_code=202,
    response_model=EpisodePublic,
    responses=problem_responses(404, 409),
)
def cancel_episode(
    episode_id: EpisodeId, episodes: EpisodesDep, runner: RunnerDep
) -> EpisodePublic:
    """Cancel: a queued episode at once; a running one stops at its next step (nothing of it
    is kept). Poll ``links.self`` until it is ``cancelled``."""
    row = _row(episodes, episode_id)
    if row.status not in ("queued", "running"):
        raise ProblemError(409, f"episode {episode_id} is already {row.status}", kind="conflict")
    try:
        runner.cancel(episode_id)
    except NotRunHereError:
        raise ProblemError(
            409, f"episode {episode_id} is not run by this service instance", kind="conflict"
        ) from None
    return EpisodePublic.from_row(_row(episodes, episode_id))


@router.get("", name="list_episodes", response_model=EpisodeList)
def list_episodes(
    episodes: EpisodesDep,
    env_id: str | None = None,
    model: str | None = None,
    planner: PlannerKind | Literal["none"] | None = None,
    status: EpisodeStatus | None = None,
    limit: ListLimit = LIST_DEFAULT,
    offset: Offset = 0,
) -> EpisodeList:
    """Newest first, filtered by env, model, planner and status."""
    rows, total = episodes.find(
        env_id=env_id, model=model, planner=planner, status=status, limit=limit, offset=offset
    )
    return EpisodeList(
        items=[EpisodePublic.from_row(r) for r in rows], total=total, limit=limit, offset=offset
    )


@router.get(
    "/{episode_id}",
    name="get_episode",
    response_model=EpisodePublic,
    responses=problem_responses(404),
)
def get_episode(episode_id: EpisodeId, episodes: EpisodesDep) -> EpisodePublic:
    return EpisodePublic.from_row(_row(episodes, episode_id))


def _floats(values: np.ndarray) -> list[float | None]:
    return [None if v != v else v for v in values.tolist()]  # NaN is not JSON


@router.get(
    "/{episode_id}/steps",
    name="get_episode_steps",
    response_model=EpisodeSteps,
    responses=problem_responses(404, 409),
)
def get_episode_steps(
    episode_id: EpisodeId,
    episodes: EpisodesDep,
    start: Annotated[int, Query(ge=0, le=MAX_INDEX)] = 0,
    stop: Annotated[int | None, Query(ge=0, le=MAX_INDEX)] = None,
) -> EpisodeSteps:
    """Actions, raw and shaped rewards, lives, Q statistics, hashes and feature timelines."""
    row = _succeeded(episodes, episode_id)
    steps, features = episodes.arrays(row)
    length = len(steps["actions"])
    end = length if stop is None else min(stop, length)
    begin = min(start, end)
    window = slice(begin, end)
    return EpisodeSteps(
        start=begin,
        stop=end,
        length=length,
        action_names=list(row.action_names),
        actions=steps["actions"][window].tolist(),
        rewards=steps["rewards"][window].tolist(),
        shaped_rewards=steps["shaped_rewards"][window].tolist(),
        lives=steps["lives"][window].tolist(),
        q_max=steps["q_max"][window].tolist(),
        q_mean=steps["q_mean"][window].tolist(),
        q_taken=steps["q_taken"][window].tolist(),
        obs_hash=[f"{h:016x}" for h in steps["obs_hash"][window].tolist()],
        features={k: _floats(v[window]) for k, v in features.items()},
    )


@router.get(
    "/{episode_id}/strategies",
    name="get_episode_strategies",
    response_model=StrategyTimeline,
    responses=problem_responses(404),
)
def get_episode_strategies(
    episode_id: EpisodeId,
    episodes: EpisodesDep,
    limit: PageLimit = PAGE_DEFAULT,
    offset: Offset = 0,
) -> StrategyTimeline:
    """The strategy timeline: each strategy with the step it took effect and where it came from."""
    _row(episodes, episode_id)
    changes, total = episodes.strategies_page(episode_id, limit=limit, offset=offset)
    return StrategyTimeline(
        total=total,
        limit=limit,
        offset=offset,
        items=[
            StrategyChangePublic(
                step=c.step,
                requested_at_step=c.requested_at_step,
                source=c.source,
                latency_ms=c.latency_ms,
                strategy=c.strategy,
            )
            for c in changes
        ],
    )


@router.get(
    "/{episode_id}/planner-calls",
    name="get_episode_planner_calls",
    response_model=PlannerCallList,
    responses=problem_responses(404),
)
def get_episode_planner_calls(
    episode_id: EpisodeId,
    episodes: EpisodesDep,
    limit: PageLimit = PAGE_DEFAULT,
    offset: Offset = 0,
) -> PlannerCallList:
    """The planner calls in order: backend, model, hashes, latency, tokens, cache hit,
    fallback."""
    _row(episodes, episode_id)
    items, total = episodes.planner_calls_page(episode_id, limit=limit, offset=offset)
    return PlannerCallList(items=items, total=total, limit=limit, offset=offset)


@router.get(
    "/{episode_id}/video",
    name="get_episode_video",
    response_class=FileResponse,
    responses={
        200: {"content": {m: {} for m in MEDIA_TYPES.values()}, "description": "The video."},
        **problem_responses(404, 409),
    },
)
def get_episode_video(episode_id: EpisodeId, episodes: EpisodesDep) -> FileResponse:
    """The recorded video (animated GIF), found by episode id only."""
    row = _succeeded(episodes, episode_id)
    path = episodes.video_path(row)
    if path is None or not path.is_file():
        raise not_found("video of episode", episode_id)
    return FileResponse(path, media_type=MEDIA_TYPES.get(path.suffix, "application/octet-stream"))

"""Video Pinball acts of many sessions through the service's act batcher: each answer is the one
its own forward gives, acts that arrive together share one forward, and a full queue is a 429.

The batcher is held (`ActBatcher.hold`) while requests queue, so what is batched with what is
decided by the test, never by timing. Sessions live in memory, so this module runs on one database
backend only (it is not a ``test_api_*`` module, conftest.py)."""

from __future__ import annotations

import base64
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import httpx
import numpy as np
import pytest
import torch
from server_fixture import LiveServer, run_server, server_settings_for
from waiting import wait_until

from hybrid_agent.executor import load_network
from hybrid_agent.serving.batching import ActBatcher
from hybrid_agent.store.models_registry import SHIPPED_MODELS_DIR

VP = "ALE/VideoPinball-v5"
WAIT_S = 60.0


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    settings = server_settings_for(tmp_path_factory.mktemp("batching"), act_batch_queue=6)
    with run_server(settings) as live:
        yield live


def batcher(live: LiveServer) -> ActBatcher:
    found = live.app.state.act_batcher
    assert isinstance(found, ActBatcher)
    return found


def open_vp(live: LiveServer) -> dict[str, Any]:
    r = live.client.post("/v1/sessions", json={"env_id": VP, "epsilon": 0.0})
    assert r.status_code == 201, r.text
    return dict(r.json())


def frames(i: int) -> np.ndarray:
    return np.random.default_rng(i).integers(0, 256, (4, 84, 84), dtype=np.uint8)


def act_body(obs: np.ndarray) -> dict[str, str]:
    return {"observation_b64": base64.b64encode(obs.tobytes()).decode()}


def batch_counts(live: LiveServer) -> dict[float, float]:
    """Cumulative histogram of the batch sizes (upper bound -> count) from /metrics."""
    text = live.client.get("/metrics").text
    counts = {}
    for line in text.splitlines():
        if line.startswith("hybrid_agent_act_batch_size_bucket"):
            bound = line.split('le="')[1].split('"')[0]
            counts[float(bound)] = float(line.rsplit(" ", 1)[1])
    return counts


def test_acts_that_arrive_together_share_one_forward_and_get_their_own_answer(
    server: LiveServer,
) -> None:
    sessions = [open_vp(server) for _ in range(6)]
    network = load_network(SHIPPED_MODELS_DIR / "videopinball-dqn")
    before = batch_counts(server)
    with (
        ThreadPoolExecutor(len(sessions)) as pool,
        httpx.Client(base_url=server.base_url, timeout=WAIT_S) as client,
    ):
        with batcher(server).hold():
            futures = [
                pool.submit(client.post, s["links"]["act"], json=act_body(frames(i)))
                for i, s in enumerate(sessions)
            ]
            wait_until(lambda: batcher(server).queued == len(sessions), "the acts to queue")
        answers = [f.result() for f in futures]
    after = batch_counts(server)
    # Exactly one more forward of 6 (buckets <= 4 unchanged, bucket <= 8 one more).
    assert after[4.0] == before.get(4.0, 0.0)
    assert after[8.0] == before.get(8.0, 0.0) + 1
    for i, r in enumerate(answers):
        assert r.status_code == 200, r.text
        with torch.inference_mode():
            q = network(torch.from_numpy(frames(i)).unsqueeze(0))[0].numpy()
        d = r.json()
        np.testing.assert_allclose(d["q_values"], q, rtol=1e-4, atol=1e-5)
        assert d["action"] == int(np.argmax(d["q_values"])) and not d["explored"]


def test_a_full_act_queue_answers_429_with_retry_after(server: LiveServer) -> None:
    sessions = [open_vp(server) for _ in range(7)]  # the queue holds 6
    with (
        ThreadPoolExecutor(6) as pool,
        httpx.Client(base_url=server.base_url, timeout=WAIT_S) as client,
    ):
        with batcher(server).hold():
            queued = [
                pool.submit(client.post, s["links"]["act"], json=act_body(frames(i)))
                for i, s in enumerate(sessions[:6])
            ]
            wait_until(lambda: batcher(server).queued == 6, "the queue to fill")
            refused = client.post(sessions[6]["links"]["act"], json=act_body(frames(6)))
        assert refused.status_code == 429
        assert refused.headers["retry-after"] == "1"
        assert refused.headers["content-type"] == "application/problem+json"
        assert all(f.result().status_code == 200 for f in queued)
    # The refused session was left as it was: its next act is its first step.
    again = server.client.post(sessions[6]["links"]["act"], json=act_body(frames(6)))
    assert again.status_code == 200 and again.json()["step"] == 0


def test_two_acts_of_one_session_are_served_one_after_the_other(server: LiveServer) -> None:
    s = open_vp(server)
    with (
        ThreadPoolExecutor(2) as pool,
        httpx.Client(base_url=server.base_url, timeout=WAIT_S) as client,
    ):
        with batcher(server).hold():
            first = pool.submit(client.post, s["links"]["act"], json=act_body(frames(1)))
            wait_until(lambda: batcher(server).queued == 1, "the first act to queue")
            # The second finds the session busy and waits for its lock in a thread, so the
            # event loop stays free: the service still answers while the first is held.
            second = pool.submit(client.post, s["links"]["act"], json=act_body(frames(2)))
            assert client.get("/livez").status_code == 200
        steps = sorted(f.result().json()["step"] for f in (first, second))
    assert steps == [0, 1]


def test_cartpole_acts_do_not_go_through_the_batcher(server: LiveServer) -> None:
    r = server.client.post("/v1/sessions", json={"env_id": "CartPole-v1"})
    assert r.status_code == 201
    with batcher(server).hold():  # a batched act would wait here for the release
        answer = server.client.post(r.json()["links"]["act"], json={"observation": [0.0] * 4})
    assert answer.status_code == 200


def inline_count(live: LiveServer) -> float:
    text = live.client.get("/metrics").text
    return next(
        float(line.rsplit(" ", 1)[1])
        for line in text.splitlines()
        if line.startswith("hybrid_agent_act_inline_total")
    )


def test_a_lone_session_acts_without_the_batcher_and_gets_the_same_answer(
    server: LiveServer,
) -> None:
    s = open_vp(server)
    executor = server.app.state.sessions.get(s["id"]).agent.executor
    shared = executor.networks[executor.default]
    # Once no other session of the model has asked for `alone_ms` (the earlier tests' did).
    wait_until(lambda: batcher(server).claim_inline(executor, shared), "the session to be alone")
    network = load_network(SHIPPED_MODELS_DIR / "videopinball-dqn")
    before, batches = inline_count(server), batch_counts(server)
    for i in range(3):
        r = server.client.post(s["links"]["act"], json=act_body(frames(i)))
        assert r.status_code == 200, r.text
        with torch.inference_mode():
            q = network(torch.from_numpy(frames(i)).unsqueeze(0))[0].numpy()
        np.testing.assert_allclose(r.json()["q_values"], q, rtol=1e-4, atol=1e-5)
        assert r.json()["step"] == i
    assert inline_count(server) == before + 3
    assert batch_counts(server) == batches  # no forward of the batcher

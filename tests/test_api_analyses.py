"""``/v1/analyses`` through a real uvicorn server on loopback, on episodes the service ran."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
from db_backends import Databases
from openai_stub import OpenAIStub, chat_reply
from server_fixture import LiveServer, run_server, server_settings_for, wait_episode

from hybrid_agent.config import PlannerSettings
from hybrid_agent.contracts import EpisodeDigest
from hybrid_agent.planner.rules import rules_analysis
from hybrid_agent.store import EpisodeRepository

VP, CP = "ALE/VideoPinball-v5", "CartPole-v1"
PROBLEM = "application/problem+json"
UNKNOWN = "f" * 32


@pytest.fixture(scope="module")
def stub() -> Iterator[OpenAIStub]:
    with OpenAIStub() as s:
        yield s


@pytest.fixture(scope="module")
def server(
    tmp_path_factory: pytest.TempPathFactory, stub: OpenAIStub, database: Databases
) -> Iterator[LiveServer]:
    planner = PlannerSettings(base_url=stub.base_url, max_retries=0, timeout_s=5)
    settings = server_settings_for(tmp_path_factory.mktemp("analyses"), planner=planner)
    with run_server(settings) as s:
        yield s


def run_episode(server: LiveServer, env_id: str, seed: int, max_steps: int) -> dict[str, Any]:
    spec = {"env_id": env_id, "seed": seed, "max_steps": max_steps, "planner": {"mode": "sync"}}
    r = server.client.post("/v1/episodes", json=spec)
    assert r.status_code == 202, r.text
    episode: dict[str, Any] = wait_episode(server.client, r.json()["id"])
    assert episode["status"] == "succeeded", episode
    return episode


@pytest.fixture(scope="module")
def episodes(server: LiveServer) -> dict[str, list[dict[str, Any]]]:
    return {
        VP: [run_episode(server, VP, seed=1, max_steps=400)],
        CP: [run_episode(server, CP, seed=s, max_steps=200) for s in (1, 2, 3)],
    }


def problem(r: Any, status: int) -> dict[str, Any]:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM)
    body: dict[str, Any] = r.json()
    assert body["status"] == status and body["instance"].startswith("/v1/analyses")
    return body


def test_analyse_a_pinball_episode_and_read_it_back(
    server: LiveServer, episodes: dict[str, list[dict[str, Any]]]
) -> None:
    vp = episodes[VP][0]
    r = server.client.post("/v1/analyses", json={"episode_ids": [vp["id"]]})
    assert r.status_code == 201, r.text
    body = r.json()
    assert r.headers["location"] == f"/v1/analyses/{body['id']}"
    assert {"id", "findings", "suggestions", "narrative", "digest", "planner_call"} <= set(body)
    digest = body["digest"]
    assert digest["episode_ids"] == [vp["id"]] and digest["total_steps"] == vp["length"]
    assert digest["raw_returns"] == [pytest.approx(vp["raw_return"])]
    assert body["planner_call"]["backend"] == "rules" and body["narrative"]
    assert body["plots"][:2] == ["returns", "actions"] and "q" in body["plots"]

    got = server.client.get(f"/v1/analyses/{body['id']}")
    assert got.status_code == 200 and got.json() == body

    md = server.client.get(f"/v1/analyses/{body['id']}", params={"format": "md"})
    assert md.headers["content-type"].startswith("text/markdown")
    assert md.text.startswith(f"# Failure analysis: {VP}") and vp["id"] in md.text

    html = server.client.get(f"/v1/analyses/{body['id']}", headers={"Accept": "text/html"})
    assert html.headers["content-type"].startswith("text/html")
    assert "default-src 'none'" in html.headers["content-security-policy"]
    assert html.text.count("data:image/png;base64,") == len(body["plots"])
    assert html.headers["vary"] == "Accept"
    md_by_accept = server.client.get(
        f"/v1/analyses/{body['id']}", headers={"Accept": "text/markdown"}
    )
    assert md_by_accept.text == md.text

    listed = server.client.get("/v1/analyses", params={"limit": 100}).json()
    mine = next(i for i in listed["items"] if i["id"] == body["id"])
    assert mine["env_id"] == VP and mine["episode_ids"] == [vp["id"]]
    assert mine["findings"] == len(body["findings"]) and listed["total"] >= 1


def test_newest_episodes_of_an_env_against_a_baseline(
    server: LiveServer, episodes: dict[str, list[dict[str, Any]]]
) -> None:
    cp = episodes[CP]
    base = cp[0]
    r = server.client.post(
        "/v1/analyses",
        json={"env_id": CP, "last": 2, "baseline": {"episode_ids": [base["id"]]}},
    )
    assert r.status_code == 201, r.text
    body = r.json()
    newest_two = [e["id"] for e in reversed(cp)][:2]
    assert body["episode_ids"] == newest_two and body["digest"]["episodes"] == 2
    assert body["baseline_episode_ids"] == [base["id"]]
    assert body["digest"]["baseline_mean_return"] == pytest.approx(base["raw_return"])


def test_unknown_ids_are_404_problems(
    server: LiveServer, episodes: dict[str, list[dict[str, Any]]]
) -> None:
    p = problem(server.client.post("/v1/analyses", json={"episode_ids": [UNKNOWN]}), 404)
    assert p["errors"][0]["field"] == "body.episode_ids.0" and UNKNOWN in p["detail"]
    vp = episodes[VP][0]["id"]
    spec = {"episode_ids": [vp], "baseline": {"episode_ids": [vp, UNKNOWN]}}
    p = problem(server.client.post("/v1/analyses", json=spec), 404)
    assert p["errors"][0]["field"] == "body.baseline.episode_ids.1"
    p = problem(server.client.post("/v1/analyses", json={"model": "no-such-model"}), 404)
    assert p["errors"][0]["field"] == "body.model" and "no-such-model" in p["detail"]
    problem(server.client.get(f"/v1/analyses/{UNKNOWN}"), 404)


def test_bad_requests_name_the_field(
    server: LiveServer, episodes: dict[str, list[dict[str, Any]]]
) -> None:
    vp, cp = episodes[VP][0]["id"], episodes[CP][0]["id"]
    before = server.client.get("/v1/analyses").json()["total"]
    p = problem(server.client.post("/v1/analyses", json={"episode_ids": [vp, cp]}), 422)
    assert p["errors"][0]["field"] == "body.episode_ids" and "different environments" in p["detail"]
    spec = {"episode_ids": [vp], "baseline": {"episode_ids": [cp]}}
    p = problem(server.client.post("/v1/analyses", json=spec), 422)
    assert p["errors"][0]["field"] == "body.baseline"
    p = problem(server.client.post("/v1/analyses", json={}), 422)
    assert "episode_ids" in p["detail"]
    spec = {"episode_ids": [vp], "planner": {"kind": "gpt"}}
    p = problem(server.client.post("/v1/analyses", json=spec), 422)
    assert p["errors"][0]["field"] == "body.planner.kind"
    p = problem(server.client.get(f"/v1/analyses/{UNKNOWN}", params={"format": "pdf"}), 422)
    assert p["errors"][0]["field"] == "query.format"
    assert server.client.get("/v1/analyses").json()["total"] == before  # nothing stored


def test_unfinished_episode_is_a_409_problem(server: LiveServer) -> None:
    queued = EpisodeRepository(server.app.state.store).create(
        env_id=CP,
        model=None,
        planner="rules",
        planner_mode="sync",
        every_n=100,
        seed=0,
        max_steps=10,
    )
    p = problem(server.client.post("/v1/analyses", json={"episode_ids": [queued.id]}), 409)
    assert p["errors"][0]["field"] == "body.episode_ids.0" and "queued" in p["detail"]


def test_invalid_llm_reply_falls_back_to_the_rules_narrative(
    server: LiveServer, stub: OpenAIStub, episodes: dict[str, list[dict[str, Any]]]
) -> None:
    stub.reset()
    invalid = {"findings": "none", "suggestions": [], "narrative": "x"}
    stub.script(chat_reply(invalid), chat_reply(invalid))
    spec = {"episode_ids": [episodes[VP][0]["id"]], "planner": {"kind": "llm"}}
    r = server.client.post("/v1/analyses", json=spec)
    assert r.status_code == 201, r.text
    body = r.json()
    assert len(stub.requests) == 2  # asked, re-asked with the validation error, gave up
    call = body["planner_call"]
    assert call["backend"] == "llm" and call["outcome"] == "fallback"
    assert call["fallback_reason"].startswith("invalid")
    digest = EpisodeDigest.model_validate(body["digest"])
    assert body["narrative"] == rules_analysis(digest).narrative


NAN_ANALYSIS = (
    '{"findings": [{"kind": "other", "summary": "s", "evidence": [{"metrics": {"m": NaN}}]}],'
    ' "suggestions": [], "narrative": "x"}'
)
DEEP = "[" * 50_000 + "]" * 50_000


@pytest.mark.parametrize("reply", [NAN_ANALYSIS, DEEP], ids=["nan", "deeply-nested"])
def test_hostile_llm_reply_falls_back_and_the_report_stays_readable(
    server: LiveServer, stub: OpenAIStub, episodes: dict[str, list[dict[str, Any]]], reply: str
) -> None:
    stub.reset()
    stub.script(chat_reply(reply), chat_reply(reply))
    spec = {"episode_ids": [episodes[VP][0]["id"]], "planner": {"kind": "llm"}}
    r = server.client.post("/v1/analyses", json=spec)
    assert r.status_code == 201, r.text
    call = r.json()["planner_call"]
    assert call["outcome"] == "fallback" and call["fallback_reason"].startswith("invalid")
    got = server.client.get(f"/v1/analyses/{r.json()['id']}")
    assert got.status_code == 200 and got.json() == r.json()

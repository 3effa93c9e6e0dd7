"""System routes, OpenAPI, problem+json for routing errors, API keys, the loopback rule."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError
from server_fixture import LiveServer, live_server, run_server, server_settings_for, wait_episode

from api.auth import check_bind
from api.cli import main as cli_main
from hybrid_agent.config import get_settings

__all__ = ["live_server"]  # the fixture
PROBLEM = "application/problem+json"
KEY_ONE, KEY_TWO = "key-one-0123456789abcdef", "key-two-0123456789abcdef"


def test_health_and_metrics(live_server: LiveServer) -> None:
    c = live_server.client
    assert c.get("/livez").json() == {"status": "ok"}
    assert c.get("/readyz").json() == {"status": "ok"}
    session = c.post("/v1/sessions", json={"env_id": "CartPole-v1"}).json()
    assert c.post(session["links"]["act"], json={"observation": [0, 0, 0, 0]}).status_code == 200
    e = c.post("/v1/episodes", json={"env_id": "CartPole-v1", "max_steps": 5, "seed": 0}).json()
    wait_episode(c, e["id"])
    text = c.get("/metrics").text
    model = session["model"] or "untrained"  # the shipped cartpole-dqn once it is there
    assert f'hybrid_agent_act_duration_seconds_count{{model="{model}"}} 1.0' in text
    assert (
        'hybrid_agent_http_request_duration_seconds_count{method="POST",'
        'route="/v1/sessions/{session_id}/act",status="200"} 1.0'
    ) in text
    assert (
        'hybrid_agent_planner_calls_total{backend="rules",capability="strategy",outcome="ok"}'
        in text
    )
    assert 'hybrid_agent_episodes_total{status="succeeded"} 1.0' in text
    assert "hybrid_agent_sessions_open 1.0" in text


def test_openapi_has_stable_operation_ids(live_server: LiveServer) -> None:
    spec = live_server.client.get("/openapi.json").json()
    ids = {op["operationId"] for path in spec["paths"].values() for op in path.values()}
    assert {
        "create_episode",
        "list_episodes",
        "get_episode",
        "get_episode_steps",
        "get_episode_strategies",
        "get_episode_planner_calls",
        "get_episode_video",
        "create_session",
        "get_session",
        "act_session",
        "step_session",
        "reset_session",
        "delete_session",
        "list_models",
        "get_model",
        "livez",
        "readyz",
        "metrics",
    } <= ids
    act = spec["paths"]["/v1/sessions/{session_id}/act"]["post"]
    assert "application/problem+json" in act["responses"]["422"]["content"]
    assert act["security"] == [{"APIKey": []}]
    assert act["requestBody"]["content"]["application/json"]["schema"]["title"] == "ActRequest"
    assert "security" not in spec["paths"]["/livez"]["get"]
    assert spec["components"]["securitySchemes"]["APIKey"]["name"] == "X-API-Key"
    docs = live_server.client.get("/docs")
    assert docs.status_code == 200 and "swagger" in docs.text.lower()


def test_routing_errors_are_problems(live_server: LiveServer) -> None:
    c = live_server.client
    missing = c.get("/v1/nothing-here")
    assert missing.status_code == 404 and missing.headers["content-type"] == PROBLEM
    assert missing.json() == {
        "type": "about:blank",
        "title": "Not Found",
        "status": 404,
        "detail": "Not Found",
        "instance": "/v1/nothing-here",
    }
    wrong = c.delete("/v1/episodes")
    assert wrong.status_code == 405 and wrong.headers["content-type"] == PROBLEM


def test_api_keys_guard_v1_but_not_health(tmp_path: Path) -> None:
    settings = server_settings_for(tmp_path, api_keys=[KEY_ONE, KEY_TWO])
    with run_server(settings) as live:
        c = live.client
        assert c.get("/livez").status_code == 200
        assert c.get("/metrics").status_code == 200
        for headers in ({}, {"X-API-Key": "wrong"}):
            r = c.get("/v1/models", headers=headers)
            assert r.status_code == 401 and r.headers["content-type"] == PROBLEM
            assert "X-API-Key" in r.json()["detail"]
        assert c.get("/v1/models", headers={"X-API-Key": KEY_TWO}).status_code == 200
        r = c.post("/v1/sessions", json={"env_id": "CartPole-v1"}, headers={"X-API-Key": KEY_ONE})
        assert r.status_code == 201


ROOT_KEY = "a-root-path-test-key-0123456789"


def test_api_keys_are_checked_under_a_root_path(tmp_path: Path) -> None:
    """Under ``--root-path`` the ASGI path starts with the prefix; the check must still apply."""
    settings = server_settings_for(tmp_path, api_keys=[ROOT_KEY])
    with run_server(settings, root_path="/api") as live:
        c = live.client  # a proxy in front would strip /api; the app sees /api/v1/...
        for path in ("/v1/models", "/v1/sessions/x/act", "/v1/nothing-here", "/x", "/docsx"):
            r = c.post(path, json={}) if path.endswith("/act") else c.get(path)
            assert r.status_code == 401, (path, r.status_code)
            assert r.headers["content-type"] == PROBLEM
        assert c.get("/v1/models", headers={"X-API-Key": ROOT_KEY}).status_code == 200
        for path in ("/livez", "/readyz", "/metrics", "/openapi.json", "/docs"):
            assert c.get(path).status_code == 200, path
        # Deny by default: a path outside every route needs the key too.
        assert c.get("/api/v1/models").status_code == 401


def test_without_keys_only_loopback_host_names_are_answered(live_server: LiveServer) -> None:
    """DNS rebinding: a page on evil.example resolving to 127.0.0.1 sends Host: evil.example."""
    c, port = live_server.client, live_server.base_url.rsplit(":", 1)[1]
    for host in (
        "evil.example",
        f"evil.example:{port}",
        "127.0.0.1.evil.example",
        "localhost.x",
        "10.0.0.1",
        "[::2]",
        "localhost:x",
        "[::1]x",
        "0.0.0.0",
    ):
        r = c.get("/v1/models", headers={"Host": host})
        assert r.status_code == 403, host
        assert r.headers["content-type"] == PROBLEM and "loopback" in r.json()["detail"]
    assert c.get("/livez", headers={"Host": "evil.example"}).status_code == 403
    for host in (
        "localhost",
        f"localhost:{port}",
        "127.0.0.1",
        "127.9.8.7:1",
        "[::1]",
        f"[::1]:{port}",
        "LOCALHOST",
    ):
        assert c.get("/v1/models", headers={"Host": host}).status_code == 200, host


def test_with_keys_any_host_name_is_answered(tmp_path: Path) -> None:
    with run_server(server_settings_for(tmp_path, api_keys=[ROOT_KEY])) as live:
        r = live.client.get("/v1/models", headers={"Host": "api.example", "X-API-Key": ROOT_KEY})
        assert r.status_code == 200


def test_without_keys_only_loopback_is_allowed() -> None:
    open_settings = get_settings()
    for host in ("127.0.0.1", "::1", "localhost", "127.0.0.2"):
        check_bind(host, open_settings)
    for host in ("0.0.0.0", "192.168.1.5", "::", "example.com"):
        with pytest.raises(ValueError, match="API keys"):
            check_bind(host, open_settings)
    check_bind("0.0.0.0", get_settings(api_keys=[KEY_ONE]))


@pytest.mark.parametrize("keys", [[""], ["short"], ["x" * 15], [KEY_ONE, ""], [" " + KEY_ONE]])
def test_empty_or_short_api_keys_are_refused(keys: list[str]) -> None:
    with pytest.raises(ValidationError, match="API key") as info:
        get_settings(api_keys=keys)
    assert all(k not in str(info.value) for k in keys if k.strip())  # never echoed


def test_serve_refuses_an_empty_api_key(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import uvicorn

    def no_serving(*args: object, **kwargs: object) -> None:
        raise AssertionError("serve started with an empty API key")

    monkeypatch.setattr(uvicorn, "run", no_serving)
    monkeypatch.setenv("HYBRID_AGENT_API_KEYS", '[""]')
    assert cli_main(["serve", "--host", "0.0.0.0", "--port", "1"]) == 2
    err = capsys.readouterr().err
    assert "api_keys" in err and "at least 16" in err and "secrets.token_urlsafe" in err


def test_serve_refuses_a_public_bind_without_keys(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("HYBRID_AGENT_API_KEYS", raising=False)
    assert cli_main(["serve", "--host", "0.0.0.0", "--port", "1"]) == 2
    assert "refusing to listen on '0.0.0.0'" in capsys.readouterr().err


def test_models_registry_lists_models_dir_checkpoints(tmp_path: Path) -> None:
    from server_fixture import write_random_checkpoint

    settings = server_settings_for(tmp_path)
    write_random_checkpoint(settings.models_dir / "cp-x", "CartPole-v1", seed=2)
    (settings.models_dir / "not-a-model").mkdir()
    with run_server(settings) as live:
        items = live.client.get("/v1/models").json()["items"]
        mine = next(m for m in items if m["name"] == "cp-x")
        assert mine["env_id"] == "CartPole-v1" and mine["source"] == "models_dir"
        assert mine["action_names"] == ["LEFT", "RIGHT"]
        assert mine["observation_shape"] == [4] and mine["observation_dtype"] == "float32"
        assert "not-a-model" not in {m["name"] for m in items}
        one = live.client.get("/v1/models/cp-x").json()
        assert one["metadata"]["format_version"] == 1
        assert live.client.get("/v1/models/nope").status_code == 404
        filtered = live.client.get("/v1/models", params={"env_id": "Acrobot-v1"}).json()
        assert filtered["items"] == []


def test_models_are_listed_in_pages(tmp_path: Path) -> None:
    from server_fixture import write_random_checkpoint

    settings = server_settings_for(tmp_path)
    for i in range(3):
        write_random_checkpoint(settings.models_dir / f"cp-{i}", "CartPole-v1", seed=i)
    with run_server(settings) as live:
        c = live.client
        whole = c.get("/v1/models").json()
        assert (whole["limit"], whole["offset"]) == (50, 0)
        names = [m["name"] for m in whole["items"]]
        assert whole["total"] == len(names) >= 5 and names == sorted(names)  # + the shipped
        paged: list[str] = []
        for offset in range(0, len(names), 2):
            page = c.get("/v1/models", params={"limit": 2, "offset": offset}).json()
            assert page["total"] == len(names) and len(page["items"]) <= 2
            paged += [m["name"] for m in page["items"]]
        assert paged == names
        one = c.get("/v1/models", params={"env_id": "CartPole-v1", "limit": 1}).json()
        assert one["total"] == 4 and [m["env_id"] for m in one["items"]] == ["CartPole-v1"]
        for bad in ({"limit": 0}, {"limit": 501}, {"offset": -1}, {"offset": 2**62 + 1}):
            r = c.get("/v1/models", params=bad)
            assert r.status_code == 422 and r.headers["content-type"] == PROBLEM, bad


def test_shipped_cartpole_executor_serves_the_first_request(live_server: LiveServer) -> None:
    """On a fresh data directory the shipped cartpole-dqn is registered and used by default."""
    c = live_server.client
    shipped = c.get("/v1/models/cartpole-dqn").json()
    assert shipped["source"] == "shipped" and shipped["env_id"] == "CartPole-v1"
    e = c.post("/v1/episodes", json={"env_id": "CartPole-v1", "seed": 0}).json()
    e = wait_episode(c, e["id"])
    assert e["status"] == "succeeded" and e["model"] == "cartpole-dqn" and not e["untrained"]
    assert e["raw_return"] >= 475  # the shipped executor balances the pole (greedy, seed 0)


def test_bad_checkpoints_are_skipped_and_reported_the_rest_are_served(tmp_path: Path) -> None:
    import shutil

    from server_fixture import write_random_checkpoint

    from hybrid_agent.store import ModelRegistry, open_store

    settings = server_settings_for(tmp_path)
    models = settings.models_dir
    write_random_checkpoint(models / "cp-good", "CartPole-v1", seed=1)
    # Registered (the files are there) but the weights are garbage: fails when loaded.
    write_random_checkpoint(models / "cp-corrupt", "CartPole-v1", seed=2)
    (models / "cp-corrupt" / "model.safetensors").write_bytes(b"\x00not safetensors" * 10)
    # Never registrable: broken metadata of every kind.
    for name, meta in {
        "bad-json": "{",
        "deep": "[" * 100_000,
        "metrics-list": '{"env_id": "CartPole-v1", "metrics": [1]}',
        "nan": '{"env_id": "CartPole-v1", "metrics": {"x": NaN}}',
        "binary": "\udcff",
    }.items():
        write_random_checkpoint(models / name, "CartPole-v1")
        (models / name / "meta.json").write_bytes(meta.encode("utf-8", "surrogateescape"))
    # Registered by an earlier run, its directory deleted since.
    store = open_store(settings)
    gone = write_random_checkpoint(tmp_path / "gone", "CartPole-v1", seed=3)
    ModelRegistry(store).register(name="cp-gone", path=gone, source="job")
    store.close()
    shutil.rmtree(gone)

    with run_server(settings) as live:
        c = live.client
        names = {m["name"] for m in c.get("/v1/models").json()["items"]}
        assert {"cartpole-dqn", "cp-good", "cp-corrupt", "cp-gone"} <= names
        assert not names & {"bad-json", "deep", "metrics-list", "nan", "binary"}
        ready = c.get("/readyz")
        assert ready.status_code == 200
        skipped = ready.json()["skipped_models"]
        for name in ("bad-json", "deep", "metrics-list", "nan", "binary"):
            assert any(s.startswith(f"{name}: ") for s in skipped), (name, skipped)

        # The env's default model still acts, with the good model as a skill.
        session = c.post("/v1/sessions", json={"env_id": "CartPole-v1"})
        assert session.status_code == 201, session.text
        assert session.json()["model"] == "cartpole-dqn"
        assert "cp-good" in session.json()["skills"]
        assert not {"cp-corrupt", "cp-gone"} & set(session.json()["skills"])
        e = c.post("/v1/episodes", json={"env_id": "CartPole-v1", "max_steps": 5, "seed": 0})
        assert e.status_code == 202, e.text
        assert wait_episode(c, e.json()["id"])["status"] == "succeeded"
        good = c.post("/v1/sessions", json={"env_id": "CartPole-v1", "model": "cp-good"})
        assert good.status_code == 201
        for name in ("cp-corrupt", "cp-gone"):
            r = c.post("/v1/sessions", json={"env_id": "CartPole-v1", "model": name})
            assert r.status_code == 422 and "can't be loaded" in r.json()["detail"], r.text
        skipped = c.get("/readyz").json()["skipped_models"]
        assert any(s.startswith("cp-corrupt: ") for s in skipped)
        assert any(s.startswith("cp-gone: ") for s in skipped)

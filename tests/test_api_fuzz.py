"""Hostile requests against every operation of the OpenAPI document: none may answer 500.

Plain loops over lists of hostile values (no randomness, so a failure is reproducible): each
path parameter, each query parameter and each request body in turn. Every answer must be a
success or a problem+json whose status the operation declares in ``/openapi.json``; the second
test checks that every operation declares the errors its shape implies.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from db_backends import Databases
from server_fixture import LiveServer, run_server, server_settings_for

from hybrid_agent.store.models_registry import MODEL_NAME
from hybrid_agent.store.rows import ID_PATTERN

PROBLEM = "application/problem+json"
HUGE = "93315752092206976108213567488"  # beyond SQLite's 64-bit integers
DEEP = "[" * 50_000 + "]" * 50_000

PATH_VALUES = [
    "x",
    "0" * 32,
    "f" * 32,
    "-1",
    HUGE,
    "%00",
    "..%2F..%2Fetc",
    "a" * 3000,
    "%F0%9F%98%80",
    "%ff%fe",
    "null",
]
QUERY_VALUES = [
    "-1",
    "0",
    "1",
    HUGE,
    "-" + HUGE,
    "9" * 5000,
    "1e309",
    "NaN",
    "",
    "x",
    "true",
    "\x00",
    "a" * 3000,
]
# Bodies that can never be a valid request anywhere (no endpoint starts work on them).
BODIES: list[bytes] = [
    b"",
    b"{",
    b"null",
    b"[]",
    b'"x"',
    b"1" * 5000,
    DEEP.encode(),
    b'{"a": ' + DEEP.encode() + b"}",
    b'"\\ud800"',
    b"\xff\xfe\x00",
    b'{"env_id": NaN}',
    b'{"env_id": "CartPole-v1", "seed": ' + HUGE.encode() + b"}",
    b'{"env_id": "CartPole-v1", "max_steps": 1e999}',
    b'{"env_id": "CartPole-v1", "total_steps": -' + HUGE.encode() + b"}",
    b'{"env_id": "' + b"x" * 10_000 + b'"}',
    b'{"env_id": {"$ne": 1}}',
    b'{"episode_ids": ["' + b"f" * 32 + b'"], "last": ' + HUGE.encode() + b"}",
]
ACT_BODIES: list[bytes] = [
    b'{"observation": [NaN, 0, 0, 0]}',
    b'{"observation": [1e999, 0, 0, 0]}',
    b'{"observation": ' + DEEP.encode() + b"}",
    b'{"observation": [0, 0, 0, 0], "reward": NaN}',
    b'{"observation": [0, 0, 0, 0], "reward": 1e999}',
    b'{"observation": [0, 0, 0, 0], "lives": ' + HUGE.encode() + b"}",
    b'{"observation": [' + HUGE.encode() + b", 0, 0, 0]}",
    b'{"observation_b64": "!!!!"}',
    b'{"observation_b64": "' + b"A" * 100_000 + b'"}',
    b'{"observation": [0, 0, 0, 0], "observation_b64": "AAAA"}',
    b'{"observation": [[0, 0], [0, 0]]}',
    b'{"observation": [true, false, null, "x"]}',
    b'{"action": ' + HUGE.encode() + b"}",
    b'{"action": -1}',
    b'{"seed": ' + HUGE.encode() + b"}",
]


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory, database: Databases) -> Iterator[LiveServer]:
    with run_server(server_settings_for(tmp_path_factory.mktemp("fuzz"))) as live:
        yield live


@pytest.fixture(scope="module")
def spec(server: LiveServer) -> dict[str, Any]:
    r = server.client.get("/openapi.json")
    assert r.status_code == 200
    out: dict[str, Any] = r.json()
    return out


def _operations(spec: dict[str, Any]) -> Iterator[tuple[str, str, dict[str, Any]]]:
    for path, operations in spec["paths"].items():
        for method, operation in operations.items():
            yield path, method.upper(), operation


def _fill(path: str, value: str | None = None) -> str:
    return re.sub(r"\{[^}]+\}", value if value is not None else "f" * 32, path)


class Checker:
    def __init__(self, server: LiveServer, spec: dict[str, Any]) -> None:
        self.client = server.client
        self.spec = spec
        self.failures: list[str] = []
        self.requests = 0

    def send(
        self,
        template: str,
        method: str,
        url: str,
        *,
        params: dict[str, str] | None = None,
        content: bytes | None = None,
        headers: dict[str, str] | None = None,
    ) -> httpx.Response:
        headers = {"content-type": "application/json", **(headers or {})}
        r = self.client.request(
            method, url, params=params, content=content, headers=headers, timeout=60
        )
        self.requests += 1
        declared = self.spec["paths"][template][method.lower()]["responses"]
        what = f"{method} {url} params={params} body={(content or b'')[:60]!r}"
        if r.status_code >= 500:
            self.failures.append(f"{what}: {r.status_code} {r.text[:200]}")
        elif r.status_code >= 400:
            if not r.headers.get("content-type", "").startswith(PROBLEM):
                self.failures.append(f"{what}: {r.status_code} is not problem+json")
            elif str(r.status_code) not in declared:
                self.failures.append(f"{what}: {r.status_code} is not declared")
            elif r.json().get("type") == "about:blank" and r.status_code not in (404, 405):
                # (about:blank is only for routing: no such path, no such method)
                self.failures.append(f"{what}: {r.status_code} has no problem type")
        return r


def test_no_hostile_request_gets_a_500_or_an_undeclared_status(
    server: LiveServer, spec: dict[str, Any]
) -> None:
    check = Checker(server, spec)
    for template, method, operation in _operations(spec):
        if template.endswith("/events"):
            continue  # streams: covered below with follow=false
        if "{" in template:
            for value in PATH_VALUES:
                check.send(template, method, _fill(template, value))
        for param in operation.get("parameters", []):
            if param["in"] not in ("query", "header"):
                continue
            for value in QUERY_VALUES:
                if param["in"] == "query":
                    check.send(template, method, _fill(template), params={param["name"]: value})
                elif value.isprintable():
                    check.send(template, method, _fill(template), headers={param["name"]: value})
        if "requestBody" in operation:
            for body in BODIES:
                check.send(template, method, _fill(template), content=body)

    # The fuzz finding that started this: an offset past SQLite's integers.
    r = check.send("/v1/analyses", "GET", f"/v1/analyses?limit=105&offset={HUGE}")
    assert r.status_code == 422

    # Operations on things that exist: a client-side session, a server-side one.
    client_side = server.client.post("/v1/sessions", json={"env_id": "CartPole-v1"}).json()
    server_side = server.client.post(
        "/v1/sessions", json={"env_id": "CartPole-v1", "client_env": False}
    ).json()
    for body in [*BODIES, *ACT_BODIES]:
        check.send(
            "/v1/sessions/{session_id}/act", "POST", client_side["links"]["act"], content=body
        )
        check.send(
            "/v1/sessions/{session_id}/step", "POST", server_side["links"]["step"], content=body
        )
        check.send(
            "/v1/sessions/{session_id}/reset", "POST", server_side["links"]["reset"], content=body
        )
    for value in QUERY_VALUES:
        if value.isprintable():
            check.send(
                "/v1/jobs/{job_id}/events",
                "GET",
                "/v1/jobs/" + "f" * 32 + "/events",
                params={"follow": "false"},
                headers={"Last-Event-ID": value},
            )
    assert check.requests > 300
    assert not check.failures, "\n".join(check.failures[:30])


def test_every_operation_declares_its_problem_responses(spec: dict[str, Any]) -> None:
    missing = []
    for path, method, operation in _operations(spec):
        responses = operation["responses"]
        expected = {"403", "500"}
        if path.startswith("/v1/"):
            expected.add("401")
        if "{" in path:
            expected.add("404")
        if operation.get("parameters") or "requestBody" in operation:
            expected.add("422")
        if "requestBody" in operation:
            expected.add("413")
        for status in sorted(expected - set(responses)):
            missing.append(f"{method} {path}: {status} not declared")
        for status, response in responses.items():
            if status[0] in "45":
                schema = response.get("content", {}).get(PROBLEM, {}).get("schema")
                if not schema or set(schema.get("required", [])) < {"type", "status", "title"}:
                    missing.append(f"{method} {path}: {status} is not problem+json")
    # Statuses that only some routes give, from what their code raises.
    specific = {
        ("POST", "/v1/sessions"): {"429"},
        ("POST", "/v1/sessions/{session_id}/act"): {"409"},
        ("POST", "/v1/sessions/{session_id}/step"): {"409"},
        ("GET", "/v1/episodes/{episode_id}/steps"): {"409"},
        ("GET", "/v1/episodes/{episode_id}/video"): {"409"},
        ("POST", "/v1/analyses"): {"404", "409"},
        ("POST", "/v1/jobs/{job_id}/cancel"): {"409"},
        ("POST", "/v1/episodes"): {"429"},
        ("POST", "/v1/episodes/{episode_id}/cancel"): {"409"},
        ("POST", "/v1/jobs"): {"409", "429"},
        ("GET", "/v1/jobs/{job_id}/events"): {"429"},
        ("GET", "/readyz"): {"503"},
    }
    for (method, path), statuses in specific.items():
        for status in sorted(statuses - set(spec["paths"][path][method.lower()]["responses"])):
            missing.append(f"{method} {path}: {status} not declared")
    assert not missing, "\n".join(missing)
    assert "HTTPValidationError" not in json.dumps(spec)


def test_every_path_id_and_the_last_event_id_are_bounded_in_the_schema(
    spec: dict[str, Any],
) -> None:
    unbounded = []
    for path, method, operation in _operations(spec):
        for param in operation.get("parameters", []):
            schema = param.get("schema", {})
            if param["in"] == "path" and not ("pattern" in schema or "maxLength" in schema):
                unbounded.append(f"{method} {path}: path {param['name']}")
    assert not unbounded, "\n".join(unbounded)
    ids = {
        "/v1/sessions/{session_id}": "session_id",
        "/v1/episodes/{episode_id}": "episode_id",
        "/v1/jobs/{job_id}": "job_id",
        "/v1/analyses/{analysis_id}": "analysis_id",
    }
    for path, name in ids.items():
        (param,) = [p for p in spec["paths"][path]["get"]["parameters"] if p["name"] == name]
        assert param["schema"]["pattern"] == ID_PATTERN and param["schema"]["maxLength"] == 32
    (model,) = spec["paths"]["/v1/models/{name}"]["get"]["parameters"]
    assert model["schema"]["pattern"] == MODEL_NAME.pattern
    events = spec["paths"]["/v1/jobs/{job_id}/events"]["get"]["parameters"]
    (header,) = [p for p in events if p["in"] == "header" and p["name"].lower() == "last-event-id"]
    assert 19 <= _max_length(header["schema"]) <= 100  # room for any seq, and no more


def _max_length(schema: dict[str, Any]) -> int:
    """maxLength of a string schema, or of the string branch of an optional one."""
    for branch in [schema, *schema.get("anyOf", [])]:
        if "maxLength" in branch:
            return int(branch["maxLength"])
    raise AssertionError(f"no maxLength in {schema}")


def test_an_id_of_the_wrong_form_names_nothing_and_an_overlong_last_event_id_is_refused(
    server: LiveServer,
) -> None:
    c = server.client
    for path in ("/v1/episodes/x", "/v1/jobs/" + "F" * 32, "/v1/analyses/" + "f" * 33):
        r = c.get(path)
        assert r.status_code == 404 and r.headers["content-type"] == PROBLEM, path
    r = c.get("/v1/jobs/" + "f" * 32 + "/events", headers={"Last-Event-ID": "1" * 65})
    assert r.status_code == 422 and r.headers["content-type"] == PROBLEM

"""A client of a running service: play CartPole locally, ask the service for every action.

    hybrid-agent serve &        # or: make run
    python examples/http_client.py --base-url http://127.0.0.1:8000

Opens a client-side session (the service acts, the env runs here), plays one episode of a
local ``gymnasium.make("CartPole-v1")`` through ``POST /v1/sessions/{id}/act``, prints the
return and closes the session. Only the standard library talks HTTP.
"""

import argparse
import json
import urllib.request
from typing import Any

import gymnasium as gym


def call(base_url: str, method: str, path: str, body: Any = None, api_key: str = "") -> Any:
    headers = {"Content-Type": "application/json"}
    if api_key:
        headers["X-API-Key"] = api_key
    data = None if body is None else json.dumps(body).encode()
    request = urllib.request.Request(base_url + path, data=data, headers=headers, method=method)
    with urllib.request.urlopen(request, timeout=30) as response:
        payload = response.read()
    return json.loads(payload) if payload else None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--base-url", default="http://127.0.0.1:8000")
    parser.add_argument("--api-key", default="", help="X-API-Key, when the service wants one")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    base, key = args.base_url.rstrip("/"), args.api_key

    session = call(base, "POST", "/v1/sessions", {"env_id": "CartPole-v1"}, key)
    print(f"session {session['id']}: model {session['model']}")
    env = gym.make("CartPole-v1")
    obs, _ = env.reset(seed=args.seed)
    episode_return, done = 0.0, False
    try:
        while not done:
            answer = call(base, "POST", session["links"]["act"], {"observation": obs.tolist()}, key)
            obs, reward, terminated, truncated, _ = env.step(answer["action"])
            episode_return += float(reward)
            done = terminated or truncated
    finally:
        call(base, "DELETE", session["links"]["self"], api_key=key)
    print(f"return {episode_return:.0f}")


if __name__ == "__main__":
    main()

"""Reward shaping from a :class:`RewardSpec`: a fixed vocabulary of terms, never code.

An ordinary Gymnasium wrapper, usable with any SB3 or CleanRL loop::

    env = RewardShapingWrapper(env, spec, describer_for("MountainCar-v0"))

The returned reward is the shaped one; ``info["raw_reward"]`` keeps the game's own reward and
``info["shaped_reward"]`` the returned one, so reported scores never include shaping.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, SupportsFloat

import gymnasium as gym
from gymnasium.utils import RecordConstructorArgs

from hybrid_agent.contracts import RewardSpec
from hybrid_agent.envs.describers import Describer
from hybrid_agent.envs.families import action_names


class RewardShapingWrapper(gym.Wrapper[Any, Any, Any, Any], RecordConstructorArgs):
    """Return ``spec``'s shaped reward; keep the game's reward in ``info["raw_reward"]``.

    Per step, with ``r`` the reward of the wrapped env (semantics of ``RewardTerm``):

    ``shaped = scale * r + step + life_lost * [info["life_lost"]] + action[a]
    + terminal * [terminated] + sum_k w_k * (gamma * phi_k(s') - phi_k(s))``

    where ``scale`` is the sum of the ``env_reward`` weights (1 without such a term) and each
    sum adds the weights of all terms of that signal. ``phi_k(s')`` is 0 when the episode
    terminates and is *not* zeroed on truncation (the state there is a real, unfinished one).
    ``phi(s)`` of the first state is taken at reset. Then ``shaped`` is clipped to
    ``[-clip, clip]`` when the spec has a clip.

    ``info["raw_reward"]`` is set to ``r`` unless an inner wrapper already set it (so a stack
    of shaping wrappers keeps the game's reward). ``life_lost`` terms need an env that reports
    ``info["life_lost"]`` (every env from ``make_env`` does); elsewhere they never fire.

    Args:
        env: The env to wrap.
        spec: The recipe; validated here against the env's action names and the describer's
            features (ValueError naming the term).
        describer: Supplies ``phi`` for ``potential`` terms; required only when there are any.
        action_names: Names of the env's actions, for ``action`` terms. Default: read from the
            env (``get_action_meanings()`` or our classic-control names).
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        spec: RewardSpec,
        describer: Describer | None = None,
        *,
        action_names: Sequence[str] | None = None,
    ) -> None:
        RecordConstructorArgs.__init__(
            self, spec=spec, describer=describer, action_names=action_names
        )
        gym.Wrapper.__init__(self, env)
        self.reward_spec = spec
        self._describer = describer
        names = self._action_names(env, spec, action_names)
        features = describer.feature_names if describer is not None else []
        for i, term in enumerate(spec.terms):
            if term.signal == "potential" and describer is None:
                raise ValueError(
                    f"reward spec terms[{i}]: signal 'potential' needs a describer "
                    f"(pass describer=describer_for(env_id))"
                )
        problems = spec.problems(names, features)
        if problems:
            raise ValueError("reward spec does not fit this env: " + "; ".join(problems))

        def total(signal: str) -> float:
            return sum(t.weight for t in spec.terms if t.signal == signal)

        has_scale = any(t.signal == "env_reward" for t in spec.terms)
        self._scale = total("env_reward") if has_scale else 1.0
        self._step = total("step")
        self._life_lost = total("life_lost")
        self._terminal = total("terminal")
        self._action: dict[int, float] = {}
        for t in spec.terms:
            if t.action is not None:
                index = names.index(t.action)
                self._action[index] = self._action.get(index, 0.0) + t.weight
        self._potentials = [(t.feature, t.weight) for t in spec.terms if t.feature is not None]
        self._phi = [0.0] * len(self._potentials)

    @staticmethod
    def _action_names(
        env: gym.Env[Any, Any], spec: RewardSpec, given: Sequence[str] | None
    ) -> list[str]:
        if given is not None:
            return list(given)
        if not any(t.signal == "action" for t in spec.terms):
            return []
        return action_names(env)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        if self._potentials:
            self._phi = self._potential_values(obs)
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        raw = float(reward)
        shaped = self._scale * raw + self._step
        if self._life_lost and info.get("life_lost", False):
            shaped += self._life_lost
        if self._action:
            shaped += self._action.get(int(action), 0.0)
        if terminated:
            shaped += self._terminal
        if self._potentials:
            shaped += self._potential_delta(obs, terminated)
        clip = self.reward_spec.clip
        if clip is not None:
            shaped = min(max(shaped, -clip), clip)
        info.setdefault("raw_reward", raw)
        info["shaped_reward"] = shaped
        return obs, shaped, terminated, truncated, info

    def _potential_values(self, obs: Any) -> list[float]:
        assert self._describer is not None  # guaranteed by the constructor's check
        values = self._describer.features(self.env, obs)
        return [values[feature] for feature, _ in self._potentials]

    def _potential_delta(self, obs: Any, terminated: bool) -> float:
        gamma = self.reward_spec.gamma
        nxt = [0.0] * len(self._potentials) if terminated else self._potential_values(obs)
        delta = sum(
            weight * (gamma * after - before)
            for (_, weight), before, after in zip(self._potentials, self._phi, nxt, strict=True)
        )
        self._phi = nxt
        return delta

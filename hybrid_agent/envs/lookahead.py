"""``ActionCheck``: a strategy's ``lookahead``, played on a copy of an Atari game.

The copy is a second ALE of the same ROM, mode and difficulty, into which the real game's
emulator state is restored before each try. Its sticky actions are off and the real game's
random generator is not copied: what the copy plays changes nothing in the real game, and it
cannot foresee the real game's sticky actions (25% in v5), so a try is a model of what follows,
not a replay of it. The real game's state is cloned once per checked step.

Where the executor's values are in game score (``values``), the plans that keep every life are
told apart by what they score *and* what the executor expects after them: the discounted score
over the horizon plus ``gamma^horizon`` times the executor's value of the state each plan ends in,
seen as the executor would see it (the copy's last frames, preprocessed as ``make_env`` does).
The copy sees only ``horizon`` steps; the executor has learned what follows them. Over an
untrained executor the values are near zero and the choice is the score's, as without them.

In training, the tries that lose a life can be kept (``record_losses``) and played again as
transitions (:meth:`ActionCheck.take_losses`): short episodes of what drains the ball, which the
learner's own games show only a few times each.

Only environments made by ``make_env`` for the atari family have a copy (:meth:`ActionCheck.of`
answers None for any other); a client-side session has no game to copy at all.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import gymnasium as gym
import numpy as np

from hybrid_agent.contracts import (
    CompiledCondition,
    Lookahead,
    LookaheadStats,
    compile_conditions,
    conditions_hold,
)
from hybrid_agent.envs.factory import FRAME_SKIP, FRAME_STACK, SCREEN_SIZE


class StateValues(Protocol):
    """What states are worth from now on, in game score: ``(B, *obs_shape) -> (B,)``, as
    ``Executor.state_values`` answers."""

    def __call__(self, obs: np.ndarray, /) -> np.ndarray: ...


@dataclass(frozen=True, slots=True)
class _Tried:
    """One plan played on the copy."""

    kept: bool  # every life kept over the horizon
    score: float  # game score over the horizon
    discounted: float  # ... discounted by gamma per step
    leaf: np.ndarray | None  # the observation the plan ends in (only when valued)


@dataclass(frozen=True, slots=True)
class CopyStep:
    """One step of a try on the copy, as the real env would have given it (``make_env``'s
    observations, raw game score)."""

    obs: np.ndarray
    action: int  # env action index
    reward: float
    next_obs: np.ndarray
    life_lost: bool  # the try's last step: a life was lost (or the game ended) here


@dataclass(frozen=True, slots=True)
class _Lost:
    """A try that lost a life, to be played again with frames by ``take_losses``."""

    state: Any
    lives: int
    prefix: tuple[int, ...]
    plan: _Compiled


@dataclass(frozen=True, slots=True)
class _Compiled:
    """A ``Lookahead`` against one env's actions: the plans to try, as action indices."""

    when: tuple[CompiledCondition, ...]
    horizon: int
    hold: int
    idle: int
    plans: tuple[tuple[int, ...], ...]  # in the order of the contract: probes, then idle


class ActionCheck:
    """Tries actions on a copy of ``env``'s game, as a :class:`Lookahead` says."""

    def __init__(
        self,
        env: gym.Env[Any, Any],
        action_names: Sequence[str],
        *,
        values: StateValues | None = None,
        gamma: float = 0.99,
        record_losses: bool = False,
    ) -> None:
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma: must be in [0, 1], got {gamma}")
        game: Any = env.unwrapped
        if not _copyable(game):
            raise ValueError(f"{game!r} is not an ALE game: nothing to copy")
        self._real = game.ale
        self._game = game
        self._action_names = list(action_names)
        # env action index -> ALE action, through every action wrapper (DropActions, say)
        wrappers: list[gym.ActionWrapper[Any, Any, Any]] = []
        layer: Any = env
        while isinstance(layer, gym.Wrapper):
            if isinstance(layer, gym.ActionWrapper):
                wrappers.append(layer)
            layer = layer.env
        ale_actions = []
        for index in range(len(self._action_names)):
            a: Any = index
            for w in wrappers:
                a = w.action(a)
            ale_actions.append(game._action_set[int(a)])
        self._ale_actions = ale_actions
        self._values = values
        self._gamma = float(gamma)
        shape = getattr(env.observation_space, "shape", None)
        frames = shape == (FRAME_STACK, SCREEN_SIZE, SCREEN_SIZE)
        if (values is not None or record_losses) and not frames:
            which = "values" if values is not None else "record_losses"
            raise ValueError(f"{which}: need make_env's observations, this env's are {shape}")
        self._record = record_losses
        self._lost: list[_Lost] = []
        self._copy: Any = None  # the second ALE, loaded on first use
        self._compiled: dict[int, tuple[Lookahead, _Compiled]] = {}
        self.stats = LookaheadStats()

    @classmethod
    def of(
        cls,
        env: gym.Env[Any, Any],
        action_names: Sequence[str],
        *,
        values: StateValues | None = None,
        gamma: float = 0.99,
        record_losses: bool = False,
    ) -> ActionCheck | None:
        """A check for ``env``, or None when its game cannot be copied (not an ALE game)."""
        if not _copyable(env.unwrapped):
            return None
        return cls(env, action_names, values=values, gamma=gamma, record_losses=record_losses)

    def reset_stats(self) -> LookaheadStats:
        """This episode's counts so far; the next ones start from zero."""
        stats, self.stats = self.stats, LookaheadStats()
        return stats

    def compile(self, look: Lookahead) -> _Compiled:
        """``look`` against this env's action names (cached; ValueError on an unknown name)."""
        cached = self._compiled.get(id(look))
        if cached is not None and cached[0] is look:
            return cached[1]
        unknown = [
            a for a in [*look.probe_actions, look.idle_action] if a not in self._action_names
        ]
        if unknown:
            raise ValueError(f"lookahead: unknown action(s) {unknown}; have {self._action_names}")
        idle = self._action_names.index(look.idle_action)
        plans = []
        for name in look.probe_actions:
            probe = self._action_names.index(name)
            for wait in range(look.max_wait + 1):
                plans.append((idle,) * wait + (probe,) * look.hold)
        plans.append(())  # idle throughout
        compiled = _Compiled(
            when=compile_conditions(look.when),
            horizon=look.horizon,
            hold=look.hold,
            idle=idle,
            plans=tuple(plans),
        )
        if len(self._compiled) > 64:  # one strategy at a time in practice; stay bounded
            self._compiled.clear()
        self._compiled[id(look)] = (look, compiled)
        return compiled

    def apply(
        self, action: int, look: Lookahead | None, features: Mapping[str, float] | None
    ) -> int:
        """:meth:`choose` on the steps where ``look``'s conditions hold on ``features``, else
        ``action`` (also when there is no lookahead)."""
        if look is None:
            return action
        plan = self.compile(look)
        return self._choose(action, plan) if conditions_hold(plan.when, features) else action

    def choose(self, action: int, look: Lookahead) -> int:
        """The action to take instead of the executor's ``action`` (the same one when it keeps
        every life over the horizon, or when nothing does); see :class:`Lookahead`."""
        return self._choose(action, self.compile(look))

    def take_losses(self, obs: np.ndarray) -> list[list[CopyStep]]:
        """The tries of the checks since the last call that lost a life, played again on the copy
        from ``obs`` (the real observation at the checked step) to the step that lost it; empty
        without ``record_losses``. The copy has no sticky actions, so a replay is exact."""
        lost, self._lost = self._lost, []
        return [self._replay(item, np.asarray(obs)) for item in lost]

    def _replay(self, lost: _Lost, obs: np.ndarray) -> list[CopyStep]:
        copy = self._copy if self._copy is not None else self._load()
        copy.restoreState(lost.state)
        plan, steps = lost.plan, []
        for t in range(plan.horizon):
            action = lost.prefix[t] if t < len(lost.prefix) else plan.idle
            reward, pair = self._act(copy, action, grab=True)
            next_obs = np.concatenate([obs[1:], _stack(pair)])
            lost_life = copy.lives() < lost.lives or copy.game_over()
            steps.append(CopyStep(obs, action, reward, next_obs, lost_life))
            if lost_life:
                break
            obs = next_obs
        return steps

    def _choose(self, action: int, plan: _Compiled) -> int:
        self.stats.checked += 1
        state = self._real.cloneState()
        lives = self._real.lives()
        own = (action,) * plan.hold
        if self._try(state, lives, own, plan, leaf=False).kept:
            return action
        # the leaf frames need a full stack inside the horizon
        valued = self._values is not None and plan.horizon >= FRAME_STACK
        if self._record:
            self._lost.append(_Lost(state, lives, own, plan))
        kept = []
        for tried in plan.plans:
            if (t := self._try(state, lives, tried, plan, leaf=valued)).kept:
                kept.append((tried[0] if tried else plan.idle, t))
            elif self._record:
                self._lost.append(_Lost(state, lives, tried, plan))
        if not kept:
            self.stats.hopeless += 1
            return action
        if valued and len(kept) > 1:
            assert self._values is not None
            after = self._values(np.stack([t.leaf for _, t in kept if t.leaf is not None]))
            worth = [
                t.discounted + self._gamma**plan.horizon * float(v)
                for (_, t), v in zip(kept, after, strict=True)
            ]
            self.stats.valued += 1
        else:
            worth = [t.score for _, t in kept]
        chosen = kept[int(np.argmax(worth))][0]  # the earliest plan on a tie
        if chosen != action:
            self.stats.replaced += 1
        return chosen

    def _try(
        self, state: Any, lives: int, prefix: tuple[int, ...], plan: _Compiled, *, leaf: bool
    ) -> _Tried:
        """Play ``prefix`` then the idle action on the copy from ``state``."""
        copy = self._copy if self._copy is not None else self._load()
        copy.restoreState(state)
        score = discounted = 0.0
        frames: list[np.ndarray] = []
        for t in range(plan.horizon):
            action = prefix[t] if t < len(prefix) else plan.idle
            grab = leaf and t >= plan.horizon - FRAME_STACK
            reward, pair = self._act(copy, action, grab=grab)
            frames += pair
            score += reward
            discounted += self._gamma**t * reward
            self.stats.copy_steps += 1
            if copy.lives() < lives or copy.game_over():
                return _Tried(False, score, discounted, None)
        return _Tried(True, score, discounted, _stack(frames) if leaf else None)

    def _act(self, copy: Any, action: int, *, grab: bool) -> tuple[float, list[np.ndarray]]:
        """One agent step on the copy: its reward, and (``grab``) the last two frames, which
        ``AtariPreprocessing`` max-pools."""
        reward, pair = 0.0, []
        for f in range(FRAME_SKIP):
            reward += copy.act(self._ale_actions[action])
            if grab and f >= FRAME_SKIP - 2:
                pair.append(copy.getScreenGrayscale())
        return reward, pair

    def _load(self) -> Any:
        import ale_py

        copy = ale_py.ALEInterface()
        copy.setLoggerMode(ale_py.LoggerMode.Error)
        copy.setFloat("repeat_action_probability", 0.0)
        copy.setInt("random_seed", 0)
        rom = ale_py.roms.get_rom_path(self._game._game)
        if rom is None:
            raise ValueError(f"no ROM for {self._game._game!r}: cannot copy the game")
        copy.loadROM(rom)
        # ale_py's AtariEnv keeps the mode and difficulty it was made with (None = default)
        mode = getattr(self._game, "_game_mode", None)
        difficulty = getattr(self._game, "_game_difficulty", None)
        if mode is not None:
            copy.setMode(mode)
        if difficulty is not None:
            copy.setDifficulty(difficulty)
        self._copy = copy
        return copy


def _copyable(game: Any) -> bool:
    """Whether ``game`` (an env's ``unwrapped``) is an ALE game whose state can be copied."""
    return hasattr(game, "ale") and hasattr(game, "_action_set")


def _stack(frames: list[np.ndarray]) -> np.ndarray:
    """The observation ``make_env`` gives after the steps whose last two frames are ``frames``:
    each step's pair max-pooled and resized as ``AtariPreprocessing`` does, then stacked."""
    import cv2

    steps = [
        cv2.resize(
            np.maximum(frames[i], frames[i + 1]),
            (SCREEN_SIZE, SCREEN_SIZE),
            interpolation=cv2.INTER_AREA,
        )
        for i in range(0, len(frames), 2)
    ]
    return np.stack(steps).astype(np.uint8, copy=False)

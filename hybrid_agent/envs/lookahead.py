"""``ActionCheck``: a strategy's ``lookahead``, played on a copy of an Atari game.

The copy is a second ALE of the same ROM, mode and difficulty, into which the real game's
emulator state is restored before each try. Its sticky actions are off and the real game's
random generator is not copied: what the copy plays changes nothing in the real game, and it
cannot foresee the real game's sticky actions (25% in v5), so a try is a model of what follows,
not a replay of it. The real game's state is cloned once per checked step. Of the plans that
keep every life, the one with the most game score over the horizon is taken (the earliest on a
tie).

A ``Lookahead`` is compiled once per strategy, with the rest of the strategy, by the executor
(:func:`compile_lookahead`, called from ``Executor``'s compile); the agent step
(``hybrid_agent/executor/step.py``) checks its conditions and calls :meth:`ActionCheck.choose`.
Only environments made by ``make_env`` for the atari family have a copy (:meth:`ActionCheck.of`
answers None for any other); a client-side session has no game to copy at all.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import gymnasium as gym
import numpy as np

from hybrid_agent.contracts import (
    CompiledCondition,
    Lookahead,
    LookaheadStats,
    compile_conditions,
)
from hybrid_agent.envs.factory import FRAME_SKIP

# What a check on the copy found (the last three of contracts' LookaheadOutcome).
Checked = Literal["kept", "replaced", "hopeless"]


@dataclass(frozen=True, slots=True)
class CompiledLookahead:
    """A ``Lookahead`` against one env's actions: the plans to try, as action indices."""

    when: tuple[CompiledCondition, ...]
    horizon: int
    hold: int
    idle: int
    plans: tuple[tuple[int, ...], ...]  # in the order of the contract: probes, then idle


def compile_lookahead(look: Lookahead, action_names: Sequence[str]) -> CompiledLookahead:
    """``look`` against ``action_names`` (ValueError naming an unknown action)."""
    names = list(action_names)
    unknown = [a for a in [*look.probe_actions, look.idle_action] if a not in names]
    if unknown:
        raise ValueError(f"strategy.lookahead: unknown action(s) {unknown}; actions: {names}")
    idle = names.index(look.idle_action)
    plans = []
    for name in look.probe_actions:
        probe = names.index(name)
        for wait in range(look.max_wait + 1):
            plans.append((idle,) * wait + (probe,) * look.hold)
    plans.append(())  # idle throughout
    return CompiledLookahead(
        when=compile_conditions(look.when),
        horizon=look.horizon,
        hold=look.hold,
        idle=idle,
        plans=tuple(plans),
    )


@dataclass(frozen=True, slots=True)
class _Tried:
    """One plan played on the copy."""

    kept: bool  # every life kept over the horizon
    score: float  # game score over the horizon


class ActionCheck:
    """Tries actions on a copy of ``env``'s game, as a compiled :class:`Lookahead` says."""

    def __init__(self, env: gym.Env[Any, Any], action_names: Sequence[str]) -> None:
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
        self._copy: Any = None  # the second ALE, loaded on first use
        self.stats = LookaheadStats()

    @classmethod
    def of(cls, env: gym.Env[Any, Any], action_names: Sequence[str]) -> ActionCheck | None:
        """A check for ``env``, or None when its game cannot be copied (not an ALE game)."""
        if not _copyable(env.unwrapped):
            return None
        return cls(env, action_names)

    def reset_stats(self) -> LookaheadStats:
        """This episode's counts so far; the next ones start from zero."""
        stats, self.stats = self.stats, LookaheadStats()
        return stats

    def choose(self, action: int, plan: CompiledLookahead) -> tuple[int, Checked]:
        """The action to take instead of the executor's ``action`` (the same one when it keeps
        every life over the horizon, or when nothing does), and what the check found; see
        :class:`Lookahead`."""
        self.stats.checked += 1
        state = self._real.cloneState()
        lives = self._real.lives()
        if self._try(state, lives, (action,) * plan.hold, plan).kept:
            return action, "kept"
        kept = []
        for prefix in plan.plans:
            if (tried := self._try(state, lives, prefix, plan)).kept:
                kept.append((prefix[0] if prefix else plan.idle, tried.score))
        if not kept:
            self.stats.hopeless += 1
            return action, "hopeless"
        chosen = kept[int(np.argmax([score for _, score in kept]))][0]  # earliest on a tie
        if chosen == action:
            return action, "kept"
        self.stats.replaced += 1
        return chosen, "replaced"

    def _try(
        self, state: Any, lives: int, prefix: tuple[int, ...], plan: CompiledLookahead
    ) -> _Tried:
        """Play ``prefix`` then the idle action on the copy from ``state``."""
        copy = self._copy if self._copy is not None else self._load()
        copy.restoreState(state)
        score = 0.0
        for t in range(plan.horizon):
            action = prefix[t] if t < len(prefix) else plan.idle
            for _ in range(FRAME_SKIP):
                score += copy.act(self._ale_actions[action])
            self.stats.copy_steps += 1
            if copy.lives() < lives or copy.game_over():
                return _Tried(False, score)
        return _Tried(True, score)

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

"""``ActionCheck``: a strategy's ``lookahead``, played on a copy of an Atari game.

The copy is a second ALE of the same ROM, mode and difficulty, into which the real game's
emulator state is restored before each try. Its sticky actions are off and the real game's
random generator is not copied: what the copy plays changes nothing in the real game, and it
cannot foresee the real game's sticky actions (25% in v5), so a try is a model of what follows,
not a replay of it. The real game's state is cloned once per checked step.

Only environments made by ``make_env`` for the atari family have a copy (:meth:`ActionCheck.of`
answers None for any other); a client-side session has no game to copy at all.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym

from hybrid_agent.contracts import (
    CompiledCondition,
    Lookahead,
    LookaheadStats,
    compile_conditions,
    conditions_hold,
)

FRAME_SKIP = 4  # as make_env's AtariPreprocessing: one agent step is 4 emulator frames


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

    def __init__(self, env: gym.Env[Any, Any], action_names: Sequence[str]) -> None:
        game: Any = env.unwrapped
        if not hasattr(game, "ale") or not hasattr(game, "_action_set"):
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
        self._compiled: dict[int, tuple[Lookahead, _Compiled]] = {}
        self.stats = LookaheadStats()

    @classmethod
    def of(cls, env: gym.Env[Any, Any], action_names: Sequence[str]) -> ActionCheck | None:
        """A check for ``env``, or None when its game cannot be copied (not an ALE game)."""
        try:
            return cls(env, action_names)
        except ValueError:
            return None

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

    def _choose(self, action: int, plan: _Compiled) -> int:
        self.stats.checked += 1
        state = self._real.cloneState()
        lives = self._real.lives()
        if self._keeps(state, lives, (action,) * plan.hold, plan)[0]:
            return action
        best: tuple[float, int] | None = None
        for tried in plan.plans:
            kept, score = self._keeps(state, lives, tried, plan)
            if kept and (best is None or score > best[0]):
                best = (score, tried[0] if tried else plan.idle)
        if best is None:
            self.stats.hopeless += 1
            return action
        if best[1] != action:
            self.stats.replaced += 1
        return best[1]

    def _keeps(
        self, state: Any, lives: int, prefix: tuple[int, ...], plan: _Compiled
    ) -> tuple[bool, float]:
        """Play ``prefix`` then the idle action on the copy from ``state``: whether every life
        is kept over the horizon, and the game score it made."""
        copy = self._copy if self._copy is not None else self._load()
        copy.restoreState(state)
        score = 0.0
        for t in range(plan.horizon):
            ale_action = self._ale_actions[prefix[t] if t < len(prefix) else plan.idle]
            for _ in range(FRAME_SKIP):
                score += copy.act(ale_action)
            self.stats.copy_steps += 1
            if copy.lives() < lives or copy.game_over():
                return False, score
        return True, score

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

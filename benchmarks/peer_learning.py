"""Learning against a peer: our DQN (as shipped, and with each new component) and SB3's DQN on
the same games, budget, env and evaluation protocol.

    python -m benchmarks.peer_learning run --agent ours --game videopinball --seed 0
    python -m benchmarks.peer_learning queue [--agents ours sb3] [--games ...] [--seeds 0 1 2]
    python -m benchmarks.peer_learning report          # table + curves from the result files

One *run* is (agent, game, seed): ``--steps`` agent steps (250k; 4 frames each) of training,
evaluated at step 0 (not ``breakout100k``) and every ``--eval-every`` steps (25k) on
``--eval-episodes`` full games (10) at epsilon 0.05 (the game's ``eval_epsilon``: 0.001 for
``breakout100k``), game ``i`` reset with seed ``EVAL_SEED + i`` (7,300,000 + i: a range no other
benchmark or test uses). Scores are the raw game score (``info["raw_reward"]``), no clipping, no
shaping, v5's sticky actions 0.25, the 108k-frame cap. Both agents train and are evaluated on
the env ``hybrid_agent.envs.make_env`` builds for the game (``GAMES``), so the preprocessing
(frame skip 4 with max-pooling, 84x84 grey, 4-frame stack, up to 30 no-ops, FIRE at reset) is
the same on both sides.

Each run writes its own result file, ``benchmarks/results/peer/<agent>-<game>-s<seed>.json``,
after every evaluation (the curve so far, training seconds, steps/s, the machine), and keeps
its checkpoint under ``runs/peer/<agent>-<game>-s<seed>/``, so a stopped run continues from
its last evaluation with ``run`` again (or ``queue``): the study can be run in parts, across
sessions. A finished run's replay is deleted; its final weights stay.

The agents (``AGENTS``): ``ours`` is the game's shipped preset (``presets.toml``) unchanged,
learning alone; ``ours_guided`` the shipped Video Pinball executor's recipe (the preset trained
under the rules planner with the guide margin; evaluated alone);
``sb3`` is Stable-Baselines3's ``DQN`` with RL-Zoo's Atari hyperparameters scaled to the
budget (``benchmarks/peer_sb3.py`` says how); ``ours_per``, ``ours_qr`` and ``ours_de`` are the
preset with one change each (prioritized replay, the quantile head, the data-efficient
schedule).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from benchmarks.common import REPO_ROOT, TrainClock, log, machine_info, positive_int, set_threads

EVAL_SEED = 7_300_000  # evaluation game i is reset with EVAL_SEED + i; no other benchmark's
EVAL_EPSILON = 0.05
RESULTS_DIR = REPO_ROOT / "benchmarks" / "results" / "peer"
RUNS_DIR = REPO_ROOT / "runs" / "peer"
RESULT_VERSION = 1


@dataclass(frozen=True)
class Game:
    env_id: str
    overrides: dict[str, Any]
    preset: str  # our shipped preset for it
    eval_epsilon: float = EVAL_EPSILON  # both agents' epsilon in its evaluation games
    # Evaluate the untrained agent at step 0 too. Off where the protocol reports only the end:
    # at epsilon 0.001 an untrained greedy net seldom presses FIRE after a lost ball, so its
    # Breakout games run to the 108k-frame cap (40 s a game here; 100 games would be an hour).
    eval_start: bool = True


GAMES = {
    # The shipped Video Pinball executor's env: six actions, without the table nudges (both
    # sides get the same action set; hybrid_agent/VideoPinball-v5 is this env).
    "videopinball": Game("ALE/VideoPinball-v5", {"nudge": 0}, "videopinball"),
    "breakout": Game("ALE/Breakout-v5", {}, "breakout"),
    # The Atari 100k protocol's env (Kaiser et al. 2019, as DER, SPR and BBF report it): no
    # sticky actions, evaluated at epsilon 0.001 as BBF's (bbf/configs/BBF.gin) at the end of
    # training only; run it with --steps 100000 --eval-every 100000 --eval-episodes 100 (BBF
    # plays 100 games). What still differs: benchmarks/notes/published_atari100k.md.
    "breakout100k": Game(
        "ALE/Breakout-v5",
        {"repeat_action_probability": 0.0},
        "breakout",
        eval_epsilon=0.001,
        eval_start=False,
    ),
}


@dataclass(frozen=True)
class Agent:
    kind: str  # "ours" or "sb3"
    overrides: dict[str, Any] = field(default_factory=dict)  # on top of the game's preset
    about: str = ""
    guided: bool = False  # the rules planner steers training episodes (evaluation: alone)


AGENTS = {
    "ours": Agent("ours", about="the game's shipped preset"),
    "sb3": Agent("sb3", about="SB3 DQN, RL-Zoo Atari hyperparameters scaled to the budget"),
    # The recipe of the shipped Video Pinball executor (its meta.json lineage): the preset,
    # trained with the rules planner's strategies steering every episode (sync, every 100
    # steps) and the guide margin (0.8) teaching their actions; evaluated alone, as SB3 is.
    "ours_guided": Agent(
        "ours",
        {"optimisation.guide_margin": 0.8},
        "the preset trained under the rules planner with the guide margin (the shipped recipe)",
        guided=True,
    ),
    "ours_per": Agent("ours", {"replay.prioritized": True}, "the preset with prioritized replay"),
    "ours_qr": Agent("ours", {"network.head": "quantile"}, "the preset with the QR-DQN head"),
    # As the Atari-100k agents do (DER, DQN with more updates per sample): an update every env
    # step instead of every fourth, and the target synced twice as often (in env steps).
    "ours_de": Agent(
        "ours",
        {"schedule.train_freq": 1, "schedule.target_update_interval": 1000},
        "data-efficient: 4x the updates per env step, target period halved",
    ),
}


@dataclass
class Point:
    step: int
    train_wall_s: float
    returns: list[float]

    @property
    def mean(self) -> float:
        return sum(self.returns) / len(self.returns)


@dataclass
class RunResult:
    """One run's file: what it is, its curve so far, and whether it reached its budget."""

    agent: str
    game: str
    seed: int
    steps: int
    eval_every: int
    eval_episodes: int
    threads: int
    settings: dict[str, Any] = field(default_factory=dict)  # the learner's hyperparameters
    points: list[Point] = field(default_factory=list)
    eval_wall_s: float = 0.0
    complete: bool = False
    sessions: list[dict[str, Any]] = field(default_factory=list)  # machine facts per process
    # (step, training seconds) at the newest checkpoint: where a resumed run's clock goes on
    checkpoint_clock: tuple[int, float] = (0, 0.0)

    @property
    def name(self) -> str:
        return run_name(self.agent, self.game, self.seed)

    def to_json(self) -> dict[str, Any]:
        last = self.points[-1] if self.points else None
        return {
            "version": RESULT_VERSION,
            "agent": self.agent,
            "game": self.game,
            "env_id": GAMES[self.game].env_id,
            "env_overrides": GAMES[self.game].overrides,
            "seed": self.seed,
            "steps": self.steps,
            "eval_every": self.eval_every,
            "eval_episodes": self.eval_episodes,
            "eval_epsilon": GAMES[self.game].eval_epsilon,
            "eval_seed": EVAL_SEED,
            "threads": self.threads,
            "settings": self.settings,
            "complete": self.complete,
            "final_mean": last.mean if self.complete and last else None,
            "train_wall_s": last.train_wall_s if last else 0.0,
            "train_sps": last.step / last.train_wall_s if last and last.train_wall_s else None,
            "eval_wall_s": self.eval_wall_s,
            "points": [
                {
                    "step": p.step,
                    "train_wall_s": p.train_wall_s,
                    "mean": p.mean,
                    "returns": p.returns,
                }
                for p in self.points
            ],
            "sessions": self.sessions,
            "checkpoint_clock": list(self.checkpoint_clock),
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> RunResult:
        return cls(
            agent=data["agent"],
            game=data["game"],
            seed=int(data["seed"]),
            steps=int(data["steps"]),
            eval_every=int(data["eval_every"]),
            eval_episodes=int(data["eval_episodes"]),
            threads=int(data["threads"]),
            settings=dict(data.get("settings", {})),
            points=[
                Point(int(p["step"]), float(p["train_wall_s"]), [float(r) for r in p["returns"]])
                for p in data["points"]
            ],
            eval_wall_s=float(data.get("eval_wall_s", 0.0)),
            complete=bool(data["complete"]),
            sessions=list(data.get("sessions", [])),
            checkpoint_clock=(int(data["checkpoint_clock"][0]), float(data["checkpoint_clock"][1])),
        )

    def save(self, results_dir: Path) -> Path:
        results_dir.mkdir(parents=True, exist_ok=True)
        path = results_dir / f"{self.name}.json"
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.to_json(), indent=1) + "\n")
        os.replace(tmp, path)  # a run killed mid-write keeps its previous file
        return path

    def resumed_seconds(self, step: int) -> float:
        """Training seconds spent before a resume from the checkpoint at ``step``."""
        if step == 0:
            return 0.0
        saved_step, seconds = self.checkpoint_clock
        if saved_step != step:
            log(f"[peer] {self.name}: no training time recorded at step {step}: unknown (nan)")
            return math.nan
        return seconds

    def keep_until(self, step: int) -> None:
        """Drop points past ``step`` (the checkpoint a resumed run continues from)."""
        self.points = [p for p in self.points if p.step <= step]


def run_name(agent: str, game: str, seed: int) -> str:
    return f"{agent}-{game}-s{seed}"


def load_result(results_dir: Path, agent: str, game: str, seed: int) -> RunResult | None:
    path = results_dir / f"{run_name(agent, game, seed)}.json"
    if not path.exists():
        return None
    return RunResult.from_json(json.loads(path.read_text()))


class Evaluations:
    """The evaluation schedule of one run: which steps, and the bookkeeping around each."""

    def __init__(self, result: RunResult, results_dir: Path, clock: TrainClock) -> None:
        self.result, self.results_dir, self.clock = result, results_dir, clock

    def due(self, step: int) -> bool:
        if step == 0 and not GAMES[self.result.game].eval_start:
            return False
        done = {p.step for p in self.result.points}
        return step % self.result.eval_every == 0 and step not in done

    def record(self, step: int, play: Callable[[], list[float]]) -> None:
        train_seconds = self.clock.seconds
        t0 = time.perf_counter()
        with self.clock.paused():
            returns = play()
        self.result.eval_wall_s += time.perf_counter() - t0
        self.result.points.append(Point(step, train_seconds, returns))
        self.result.save(self.results_dir)
        mean = sum(returns) / len(returns)
        log(f"[peer] {self.result.name} step {step:,}: mean {mean:,.1f} over {len(returns)} games")


# --------------------------------------------------------------------------- our side


def run_ours(result: RunResult, run_dir: Path, results_dir: Path) -> None:
    from benchmarks.common import our_config
    from hybrid_agent.envs import EnvSpec
    from hybrid_agent.executor import DQN, latest_checkpoint

    game, agent = GAMES[result.game], AGENTS[result.agent]
    sets = [
        f"{k}={json.dumps(v) if not isinstance(v, str) else v}" for k, v in agent.overrides.items()
    ]
    # Evaluations are this script's; a checkpoint at each one is what --resume continues from.
    config = our_config(
        game.preset,
        sets,
        eval_every=0,
        checkpoint_every=result.eval_every,
        torch_threads=result.threads,
    )
    result.settings = {
        "preset": game.preset,
        "overrides": agent.overrides,
        "config": config.model_dump(mode="json"),
    }
    found = latest_checkpoint(run_dir)
    if found is not None:
        dqn = DQN.load(found, resume=True, run_dir=run_dir)
        result.keep_until(dqn.num_timesteps)
        log(f"[peer] {result.name}: resumed at step {dqn.num_timesteps:,} from {found}")
    else:
        result.points = []
        dqn = DQN(
            config=config,
            env=EnvSpec(game.env_id, game.overrides),
            seed=result.seed,
            run_dir=run_dir,
        )
    evals = Evaluations(result, results_dir, TrainClock(result.resumed_seconds(dqn.num_timesteps)))

    def play() -> list[float]:
        return dqn.evaluate(result.eval_episodes, epsilon=game.eval_epsilon, seed=EVAL_SEED)

    def on_step(progress: Any) -> None:
        if evals.due(progress.step):  # the checkpoint of this step is already written
            result.checkpoint_clock = (progress.step, evals.clock.seconds)
            result.save(results_dir)  # before the games: a run stopped in them resumes here
            evals.record(progress.step, play)

    strategist = None
    if agent.guided:
        from hybrid_agent.planner.rules import RulesPlanner
        from hybrid_agent.training.strategist import PlanningStrategist

        strategist = PlanningStrategist.for_dqn(dqn, RulesPlanner())
    try:
        if evals.due(dqn.num_timesteps):
            evals.record(dqn.num_timesteps, play)
        remaining = max(result.steps - dqn.num_timesteps, 0)
        dqn.learn(remaining, callback=on_step, progress_bar=False, strategist=strategist)
        if evals.due(dqn.num_timesteps):
            evals.record(dqn.num_timesteps, play)
    finally:
        if strategist is not None:
            strategist.close()
    dqn.save(run_dir / "final")


# --------------------------------------------------------------------------- the driver


def run_one(agent: str, game: str, seed: int, args: argparse.Namespace) -> RunResult:
    results_dir, run_dir = args.results_dir, args.runs_dir / run_name(agent, game, seed)
    result = load_result(results_dir, agent, game, seed)
    if result is not None and result.complete:
        log(f"[peer] {result.name}: complete, nothing to do")
        return result
    fresh = RunResult(
        agent, game, seed, args.steps, args.eval_every, args.eval_episodes, args.threads
    )
    if result is None or (result.steps, result.eval_every, result.eval_episodes) != (
        fresh.steps,
        fresh.eval_every,
        fresh.eval_episodes,
    ):
        if result is not None:
            raise SystemExit(
                f"{results_dir}/{fresh.name}.json was made with steps={result.steps}, eval_every="
                f"{result.eval_every}, eval_episodes={result.eval_episodes}: delete it (and "
                f"{run_dir}) to start over with other settings"
            )
        result = fresh
    set_threads(args.threads)
    result.sessions.append(machine_info(args.threads))
    run_dir.mkdir(parents=True, exist_ok=True)
    if AGENTS[agent].kind == "sb3":
        from benchmarks.peer_sb3 import run_sb3

        run_sb3(result, run_dir, results_dir, EVAL_SEED, GAMES[game].eval_epsilon, GAMES[game])
    else:
        run_ours(result, run_dir, results_dir)
    result.complete = True
    result.save(results_dir)
    for replay in run_dir.rglob("replay*"):
        replay.unlink()  # the run is done: no resume needs it
    log(f"[peer] {result.name}: complete, final mean {result.points[-1].mean:,.1f}")
    return result


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.peer_learning", description=__doc__.splitlines()[0]
    )
    sub = p.add_subparsers(dest="command", required=True)
    for name in ("run", "queue"):
        s = sub.add_parser(name)
        if name == "run":
            s.add_argument("--agent", choices=sorted(AGENTS), required=True)
            s.add_argument("--game", choices=sorted(GAMES), required=True)
            s.add_argument("--seed", type=int, default=0)
        else:
            s.add_argument("--agents", nargs="+", choices=sorted(AGENTS), default=["ours", "sb3"])
            s.add_argument("--games", nargs="+", choices=sorted(GAMES), default=sorted(GAMES))
            s.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
        s.add_argument("--steps", type=positive_int, default=250_000)
        s.add_argument("--eval-every", type=positive_int, default=25_000)
        s.add_argument("--eval-episodes", type=positive_int, default=10)
        s.add_argument("--threads", type=positive_int, default=1, help="torch threads, both sides")
        s.add_argument("--results-dir", type=Path, default=RESULTS_DIR)
        s.add_argument("--runs-dir", type=Path, default=RUNS_DIR)
    r = sub.add_parser("report")
    r.add_argument("--results-dir", type=Path, default=RESULTS_DIR)
    r.add_argument("--png", type=Path, help="the curves' plot (default: in --results-dir)")
    args = p.parse_args(argv)
    if args.command != "report" and args.steps % args.eval_every:
        p.error("--steps must be a multiple of --eval-every")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    if args.command == "run":
        run_one(args.agent, args.game, args.seed, args)
    elif args.command == "queue":
        # seed-major order: every agent and game gets its first seed before any gets a second
        for seed in args.seeds:
            for game in args.games:
                for agent in args.agents:
                    run_one(agent, game, seed, args)
    else:
        from benchmarks.peer_report import report

        report(args.results_dir, args.png or args.results_dir / "peer_learning.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

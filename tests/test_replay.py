"""Replay buffers: stack reconstruction, wrap-around, episode ends, n-step targets, persistence.

Every buffer is checked against `Reference`, a brute-force log that keeps each transition's
full stacked obs and next_obs and computes n-step targets with plain loops.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import ale_py
import gymnasium as gym
import numpy as np
import pytest
from gymnasium.wrappers import AtariPreprocessing, FrameStackObservation

from hybrid_agent.executor.replay import (
    FrameReplayBuffer,
    Replay,
    ReplayBuffer,
    ReplaySample,
    load_replay,
    make_replay,
)

FRAME = (7, 5)  # small frames keep the tests fast; nothing in the buffer depends on 84x84
STACK = 4


@dataclass
class Transition:
    obs: np.ndarray
    action: int
    reward: float
    next_obs: np.ndarray
    terminated: bool
    truncated: bool
    episode_start: bool


@dataclass
class Reference:
    """Every transition ever added, stacked obs stored twice; targets by explicit loops."""

    capacity: int
    n_step: int
    gamma: float
    log: list[Transition] = field(default_factory=list)

    def add(self, transition: Transition) -> None:
        self.log.append(transition)

    def logical(self, slot: int) -> int:
        """The logical index of the newest transition stored in ring slot `slot`."""
        count = len(self.log)
        return max(range(slot, count, self.capacity))

    def complete(self, index: int) -> bool:
        for j in range(self.n_step):
            if index + j >= len(self.log):
                return False
            if self.log[index + j].terminated or self.log[index + j].truncated:
                return True
        return True

    def target(self, index: int) -> tuple[float, float, np.ndarray]:
        """(n-step return, discount, bootstrap obs) of the window starting at `index`."""
        total = 0.0
        for j in range(self.n_step):
            step = self.log[index + j]
            total += self.gamma**j * step.reward
            if step.terminated:
                return total, 0.0, step.next_obs
            if step.truncated:
                return total, self.gamma ** (j + 1), step.next_obs
        return total, self.gamma**self.n_step, self.log[index + self.n_step - 1].next_obs

    def frame_footprint(self, first: int) -> int:
        """Frames a frame ring needs to keep transitions `first..` (each start adds a stack)."""
        starts = sum(t.episode_start for t in self.log[first + 1 :])
        return STACK + (len(self.log) - first) + STACK * starts


def frame_episodes(rng: np.random.Generator, lengths: list[int], *, padded: bool = True):
    """Yield transitions like FrameStackObservation gives them, with random frames.

    `padded`: the first stack is the reset frame repeated (the env's padding); otherwise the
    first stack holds distinct frames, which the buffer must reproduce just as exactly.
    """
    for length in lengths:
        if padded:
            obs = np.repeat(rng.integers(0, 256, (1, *FRAME), dtype=np.uint8), STACK, axis=0)
        else:
            obs = rng.integers(0, 256, (STACK, *FRAME), dtype=np.uint8)
        for step in range(length):
            new_frame = rng.integers(0, 256, (1, *FRAME), dtype=np.uint8)
            next_obs = np.concatenate([obs[1:], new_frame])
            last = step == length - 1
            terminated = last and bool(rng.integers(2))
            yield Transition(
                obs=obs,
                action=int(rng.integers(9)),
                reward=float(rng.normal()),
                next_obs=next_obs,
                terminated=terminated,
                truncated=last and not terminated,
                episode_start=step == 0,
            )
            obs = next_obs


def vector_episodes(rng: np.random.Generator, lengths: list[int]):
    """Yield low-dimensional float transitions; a truncated episode's final obs is its own."""
    for length in lengths:
        obs = rng.normal(size=3).astype(np.float32)
        for step in range(length):
            next_obs = rng.normal(size=3).astype(np.float32)
            last = step == length - 1
            terminated = last and bool(rng.integers(2))
            yield Transition(
                obs=obs,
                action=int(rng.integers(2)),
                reward=float(rng.normal()),
                next_obs=next_obs,
                terminated=terminated,
                truncated=last and not terminated,
                episode_start=step == 0,
            )
            obs = next_obs


def random_lengths(rng: np.random.Generator, n_episodes: int) -> list[int]:
    lengths = [int(n) for n in rng.integers(1, 12, size=n_episodes)]
    lengths[:3] = [1, 1, 5]  # length-1 episodes back to back, right at the start
    lengths[-2] = 1
    return lengths


def feed(buffer: Replay, reference: Reference, transition: Transition) -> None:
    buffer.add(
        transition.obs,
        transition.action,
        transition.reward,
        transition.next_obs,
        transition.terminated,
        transition.truncated,
    )
    reference.add(transition)


def check_sample(sample: ReplaySample, reference: Reference, stored: int) -> set[int]:
    """Assert every row equals the reference; return the logical indices drawn."""
    count = len(reference.log)
    drawn = set()
    for row, slot in enumerate(sample.indices):
        index = reference.logical(int(slot))
        assert index >= count - stored, "drew a transition that is no longer stored"
        assert reference.complete(index), "drew an incomplete n-step window"
        expected_return, expected_discount, expected_next = reference.target(index)
        step = reference.log[index]
        np.testing.assert_array_equal(sample.obs[row], step.obs, strict=True)
        np.testing.assert_array_equal(sample.next_obs[row], expected_next, strict=True)
        assert sample.actions[row] == step.action
        assert sample.returns[row] == pytest.approx(expected_return, rel=1e-5, abs=1e-5)
        assert sample.discounts[row] == pytest.approx(expected_discount, rel=1e-6)
        drawn.add(index)
    return drawn


def valid_indices(reference: Reference, stored: int) -> set[int]:
    count = len(reference.log)
    return {i for i in range(count - stored, count) if reference.complete(i)}


def test_frame_stacks_rebuilt_bit_exact_across_episodes() -> None:
    rng = np.random.default_rng(0)
    buffer = FrameReplayBuffer(capacity=1_000, frame_shape=FRAME, stack=STACK, seed=1)
    reference = Reference(capacity=1_000, n_step=1, gamma=0.99)
    for padded in (True, False):
        for transition in frame_episodes(rng, random_lengths(rng, 40), padded=padded):
            feed(buffer, reference, transition)
    assert len(buffer) == len(reference.log) < 1_000
    sample = buffer.sample(4_000)
    assert sample.obs.shape == (4_000, STACK, *FRAME) and sample.obs.dtype == np.uint8
    assert sample.actions.dtype == np.int64 and sample.indices.dtype == np.int64
    assert sample.returns.dtype == np.float32 and sample.discounts.dtype == np.float32
    drawn = check_sample(sample, reference, len(buffer))
    assert drawn == valid_indices(reference, len(buffer))  # every stored transition reachable


@pytest.mark.parametrize("n_step", [1, 3])
def test_frame_ring_wraparound_never_returns_stale_frames(n_step: int) -> None:
    rng = np.random.default_rng(n_step)
    capacity = 37
    buffer = FrameReplayBuffer(
        capacity=capacity, frame_shape=FRAME, stack=STACK, n_step=n_step, gamma=0.9, seed=2
    )
    reference = Reference(capacity=capacity, n_step=n_step, gamma=0.9)
    for added, transition in enumerate(frame_episodes(rng, random_lengths(rng, 120))):
        feed(buffer, reference, transition)
        count = len(reference.log)
        # The buffer keeps the longest suffix (at most `capacity`) whose frames still fit.
        expected_len = max(
            k
            for k in range(1, min(capacity, count) + 1)
            if reference.frame_footprint(count - k) <= capacity + STACK
        )
        assert len(buffer) == expected_len
        if added % 7 == 0 and valid_indices(reference, len(buffer)):
            check_sample(buffer.sample(64), reference, len(buffer))
    assert len(reference.log) > 10 * capacity
    drawn = check_sample(buffer.sample(3_000), reference, len(buffer))
    assert drawn == valid_indices(reference, len(buffer))


@pytest.mark.parametrize("n_step", [1, 3])
def test_plain_buffer_wraparound_matches_reference(n_step: int) -> None:
    rng = np.random.default_rng(10 + n_step)
    capacity = 29
    buffer = ReplayBuffer(capacity=capacity, obs_shape=3, n_step=n_step, gamma=0.9, seed=3)
    reference = Reference(capacity=capacity, n_step=n_step, gamma=0.9)
    for added, transition in enumerate(vector_episodes(rng, random_lengths(rng, 80))):
        feed(buffer, reference, transition)
        assert len(buffer) == min(capacity, len(reference.log))
        if added % 5 == 0 and valid_indices(reference, len(buffer)):
            check_sample(buffer.sample(64), reference, len(buffer))
    drawn = check_sample(buffer.sample(2_000), reference, len(buffer))
    assert drawn == valid_indices(reference, len(buffer))


MakeObs = Callable[..., np.ndarray]  # make_obs() opens an episode, make_obs(obs) steps it


def scripted_episodes(make_obs: MakeObs) -> list[Transition]:
    """Episode A terminates after 4 steps, B is truncated after 2, C is still running (4)."""
    transitions: list[Transition] = []
    for rewards, end in (([1, 2, 3, 4], "terminated"), ([10, 20], "truncated"), ([5, 6, 7, 8], "")):
        obs = make_obs()
        for step, reward in enumerate(rewards):
            next_obs = make_obs(obs)
            last = step == len(rewards) - 1
            transitions.append(
                Transition(
                    obs=obs,
                    action=len(transitions),  # the action doubles as the logical index
                    reward=float(reward),
                    next_obs=next_obs,
                    terminated=last and end == "terminated",
                    truncated=last and end == "truncated",
                    episode_start=step == 0,
                )
            )
            obs = next_obs
    return transitions


def scripted_buffers() -> list[tuple[Replay, MakeObs]]:
    counter = iter(range(1, 10_000))

    def vector_obs(previous: np.ndarray | None = None) -> np.ndarray:
        return np.full(3, next(counter), dtype=np.float32)

    def frame_obs(previous: np.ndarray | None = None) -> np.ndarray:
        frame = np.full((1, *FRAME), next(counter), dtype=np.uint8)
        if previous is None:
            return np.repeat(frame, STACK, axis=0)
        return np.concatenate([previous[1:], frame])

    return [
        (ReplayBuffer(capacity=50, obs_shape=3, n_step=3, gamma=0.9, seed=0), vector_obs),
        (FrameReplayBuffer(capacity=50, frame_shape=FRAME, n_step=3, gamma=0.9, seed=0), frame_obs),
    ]


@pytest.mark.parametrize("case", range(2), ids=["plain", "frames"])
def test_n_step_returns_exact_across_termination_and_truncation(case: int) -> None:
    buffer, make_obs = scripted_buffers()[case]
    transitions = scripted_episodes(make_obs)
    for t in transitions:
        buffer.add(t.obs, t.action, t.reward, t.next_obs, t.terminated, t.truncated)
    # start -> (return, discount, logical index whose next_obs is the bootstrap obs)
    expected = {
        0: (1 + 0.9 * 2 + 0.81 * 3, 0.729, 2),  # full window inside episode A
        1: (2 + 0.9 * 3 + 0.81 * 4, 0.0, 3),  # reaches A's termination at its 3rd step
        2: (3 + 0.9 * 4, 0.0, 3),
        3: (4.0, 0.0, 3),
        4: (10 + 0.9 * 20, 0.81, 5),  # truncation: bootstrap from B's real final obs
        5: (20.0, 0.9, 5),
        6: (5 + 0.9 * 6 + 0.81 * 7, 0.729, 8),  # C is running: only full windows are drawn
        7: (6 + 0.9 * 7 + 0.81 * 8, 0.729, 9),
    }
    sample = buffer.sample(500)
    assert set(sample.actions.tolist()) == set(expected)  # starts 8 and 9 are incomplete
    for row, start in enumerate(sample.actions.tolist()):
        expected_return, expected_discount, bootstrap = expected[start]
        assert sample.returns[row] == pytest.approx(expected_return, rel=1e-6)
        assert sample.discounts[row] == pytest.approx(expected_discount, rel=1e-6)
        np.testing.assert_array_equal(sample.obs[row], transitions[start].obs)
        np.testing.assert_array_equal(sample.next_obs[row], transitions[bootstrap].next_obs)


@pytest.mark.parametrize("case", range(2), ids=["plain", "frames"])
def test_single_step_episodes_termination_vs_truncation(case: int) -> None:
    buffer, make_obs = scripted_buffers()[case]
    ends = [(True, False), (False, True), (True, True), (False, False)]
    final_obs = []
    for action, (terminated, truncated) in enumerate(ends):
        obs = make_obs()
        next_obs = make_obs(obs)
        final_obs.append(next_obs)
        buffer.add(obs, action, 1.0, next_obs, terminated, truncated)
    sample = buffer.sample(200)
    # With n_step=3 each ended 1-step episode is one complete window; the open one (3) is not.
    assert set(sample.actions.tolist()) == {0, 1, 2}
    for row, action in enumerate(sample.actions.tolist()):
        terminated, _ = ends[action]  # termination wins when both flags are set
        assert sample.discounts[row] == (0.0 if terminated else pytest.approx(0.9))
        assert sample.returns[row] == 1.0
        np.testing.assert_array_equal(sample.next_obs[row], final_obs[action])


@pytest.mark.parametrize("case", range(2), ids=["plain", "frames"])
def test_obs_that_does_not_continue_truncates_the_previous_episode(case: int) -> None:
    buffer, make_obs = scripted_buffers()[case]
    first = make_obs()
    second = make_obs(first)
    buffer.add(first, 0, 1.0, second, False, False)
    buffer.add(second, 1, 2.0, make_obs(second), False, False)
    restart = make_obs()  # the caller reset the env without ending the episode
    buffer.add(restart, 2, 4.0, make_obs(restart), True, False)
    sample = buffer.sample(300)
    returns = dict(zip(sample.actions.tolist(), sample.returns.tolist(), strict=True))
    discounts = dict(zip(sample.actions.tolist(), sample.discounts.tolist(), strict=True))
    # Windows stop at the abandoned episode's last transition and bootstrap from it.
    assert returns == pytest.approx({0: 1 + 0.9 * 2, 1: 2.0, 2: 4.0})
    assert discounts == pytest.approx({0: 0.81, 1: 0.9, 2: 0.0})
    for row, action in enumerate(sample.actions.tolist()):
        if action == 2:
            np.testing.assert_array_equal(sample.obs[row], restart)


@pytest.mark.parametrize("wrapped", [False, True])
def test_save_load_round_trip(tmp_path: Path, wrapped: bool) -> None:
    rng = np.random.default_rng(5)
    lengths = random_lengths(rng, 30 if wrapped else 6)
    frames = FrameReplayBuffer(capacity=60, frame_shape=FRAME, n_step=3, seed=7)
    plain = ReplayBuffer(capacity=60, obs_shape=3, n_step=3, seed=7)
    frame_log = list(frame_episodes(rng, lengths))
    vector_log = list(vector_episodes(rng, lengths))
    for buffer, log in ((frames, frame_log), (plain, vector_log)):
        half = len(log) - 5  # stop mid-episode so the loaded buffer must continue it
        for t in log[:half]:
            buffer.add(t.obs, t.action, t.reward, t.next_obs, t.terminated, t.truncated)
        assert (half > buffer.capacity) == wrapped
        buffer.sample(16)  # advance the RNG: the saved state must be the current one
        path = tmp_path / f"{type(buffer).__name__}.npz"
        buffer.save(path)
        with np.load(path, allow_pickle=False) as data:  # readable without pickle
            assert all(data[name].dtype != object for name in data.files)
        loaded = type(buffer).load(path)
        assert type(load_replay(path)) is type(buffer)
        assert len(loaded) == len(buffer) and loaded.nbytes == buffer.nbytes
        for t in log[half:]:
            for b in (buffer, loaded):
                b.add(t.obs, t.action, t.reward, t.next_obs, t.terminated, t.truncated)
        original, restored = buffer.sample(128), loaded.sample(128)
        for name in ReplaySample.__dataclass_fields__:
            np.testing.assert_array_equal(getattr(restored, name), getattr(original, name))
    with pytest.raises(ValueError, match="path"):
        ReplayBuffer.load(tmp_path / "FrameReplayBuffer.npz")


def test_load_rejects_foreign_and_corrupt_files(tmp_path: Path) -> None:
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, obs=np.zeros(3))
    with pytest.raises(ValueError, match="not a hybrid_agent replay"):
        load_replay(foreign)
    buffer = ReplayBuffer(capacity=4, obs_shape=3, seed=0)
    buffer.add(np.zeros(3), 0, 0.0, np.ones(3), False, False)
    good = tmp_path / "good.npz"
    buffer.save(good)
    with np.load(good, allow_pickle=False) as data:
        arrays = {name: data[name] for name in data.files}
    truncated = tmp_path / "truncated.npz"
    np.savez(truncated, **{k: v for k, v in arrays.items() if k != "next_obs"})
    with pytest.raises(ValueError, match="not a valid replay file"):
        ReplayBuffer.load(truncated)
    reshaped = tmp_path / "reshaped.npz"
    np.savez(reshaped, **{**arrays, "obs": np.zeros((2, 3), dtype=np.float32)})
    with pytest.raises(ValueError, match="'obs' has shape"):
        ReplayBuffer.load(reshaped)


def test_nbytes_of_full_size_frame_buffer_is_one_frame_per_transition() -> None:
    capacity = 100_000
    buffer = FrameReplayBuffer(capacity=capacity, seed=0)  # np.empty: pages stay untouched
    stacked_twice = capacity * 2 * STACK * 84 * 84
    assert buffer.nbytes < 0.15 * stacked_twice
    frames = (capacity + STACK) * 84 * 84
    # action, reward, terminated, truncated, guide, frame position
    per_transition = 8 + 4 + 1 + 1 + 2 + 8
    assert buffer.nbytes == frames + capacity * per_transition
    plain = ReplayBuffer(capacity=1_000, obs_shape=(4,), seed=0)
    assert plain.nbytes == 1_000 * (2 * 4 * 4 + 8 + 4 + 1 + 1 + 2)


def test_invalid_arguments_name_the_field() -> None:
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(capacity=0, obs_shape=3)
    with pytest.raises(ValueError, match="n_step"):
        FrameReplayBuffer(capacity=10, n_step=0)
    with pytest.raises(ValueError, match="gamma"):
        ReplayBuffer(capacity=10, obs_shape=3, gamma=1.5)
    with pytest.raises(ValueError, match="stack"):
        FrameReplayBuffer(capacity=10, stack=0)
    buffer = FrameReplayBuffer(capacity=10, frame_shape=FRAME, n_step=2)
    with pytest.raises(ValueError, match="batch_size"):
        buffer.sample(4)  # empty
    obs = np.zeros((STACK, *FRAME), dtype=np.uint8)
    with pytest.raises(ValueError, match=r"next_obs: expected shape \(4, 7, 5\)"):
        buffer.add(obs, 0, 0.0, obs[:, :3], False, False)
    with pytest.raises(ValueError, match="next_obs: must be obs shifted"):
        buffer.add(obs, 0, 0.0, np.ones_like(obs), False, False)
    buffer.add(obs, 0, 0.0, obs, False, False)
    with pytest.raises(ValueError, match="no complete 2-step transition"):
        buffer.sample(4)  # one transition of a running episode: its window is not complete
    assert len(buffer) == 1
    with pytest.raises(ValueError, match="batch_size"):
        ReplayBuffer(capacity=10, obs_shape=3).sample(0)


def test_make_replay_picks_the_layout_for_the_observation_space() -> None:
    frames = make_replay(capacity=8, obs_shape=(4, 84, 84), obs_dtype=np.uint8, n_step=3)
    assert isinstance(frames, FrameReplayBuffer) and frames.obs_shape == (4, 84, 84)
    assert frames.n_step == 3 and frames.capacity == 8
    plain = make_replay(capacity=8, obs_shape=(4,), gamma=0.5)
    assert isinstance(plain, ReplayBuffer) and plain.obs_shape == (4,) and plain.gamma == 0.5
    assert isinstance(frames, Replay) and isinstance(plain, Replay)


def test_frames_from_the_real_atari_pipeline_come_back_bit_exact() -> None:
    # The DQN preprocessing of make_env (docs/ARCHITECTURE.md, envs/factory.py), built directly
    # so only the wrappers' contract is tested.
    gym.register_envs(ale_py)
    env = gym.make("ALE/VideoPinball-v5", frameskip=1, max_episode_steps=60)
    env = FrameStackObservation(
        AtariPreprocessing(env, frame_skip=4, screen_size=84, grayscale_obs=True, noop_max=30),
        stack_size=STACK,
    )
    buffer = FrameReplayBuffer(capacity=500, n_step=3, seed=0)
    reference = Reference(capacity=500, n_step=3, gamma=0.99)
    env.action_space.seed(0)
    obs, _ = env.reset(seed=0)
    start = True
    for _ in range(150):  # several episodes: max_episode_steps counts frames, not agent steps
        action = int(env.action_space.sample())
        next_obs, reward, terminated, truncated, _ = env.step(action)
        transition = Transition(obs, action, float(reward), next_obs, terminated, truncated, start)
        feed(buffer, reference, transition)
        start = terminated or truncated
        obs = env.reset()[0] if start else next_obs
    env.close()
    assert sum(t.truncated for t in reference.log) >= 3
    drawn = check_sample(buffer.sample(1_000), reference, len(buffer))
    assert drawn == valid_indices(reference, len(buffer))

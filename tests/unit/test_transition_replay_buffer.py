"""TransitionReplayBuffer hands out the n-step transitions EpisodeReplayBuffer would, with infos."""

from __future__ import annotations

import numpy as np
import pytest
from ray.rllib.env.single_agent_episode import SingleAgentEpisode

from bidirpen_ray.algorithms.bidir_sac.transition_replay_buffer import TransitionReplayBuffer

GAMMA = 0.9


def make_episode(length: int, *, terminated: bool, offset: float) -> SingleAgentEpisode:
    episode = SingleAgentEpisode(
        observations=[np.array([offset + t], dtype=np.float32) for t in range(length + 1)],
        infos=[{"t": t, "offset": offset} for t in range(length + 1)],
        actions=[t % 3 for t in range(length)],
        rewards=[offset + 0.1 * t for t in range(length)],
        terminated=terminated,
        truncated=not terminated,
        len_lookback_buffer=0,
    )
    return episode.to_numpy()


@pytest.fixture
def buffer() -> TransitionReplayBuffer:
    buf = TransitionReplayBuffer(capacity=1000)
    buf.add([make_episode(5, terminated=True, offset=0.0)])
    buf.add([make_episode(4, terminated=False, offset=100.0)])
    return buf


@pytest.mark.parametrize("n_step", [1, 3])
def test_every_sampled_transition_matches_its_source_episode(
    buffer: TransitionReplayBuffer, n_step: int
) -> None:
    sources = {float(e.get_observations(0)[0]): e for e in buffer.episodes}
    sampled = buffer.sample(num_items=200, n_step=n_step, gamma=GAMMA, sample_episodes=True)
    assert len(sampled) == 200
    seen = set()
    for item in sampled:
        assert len(item) == 1
        start, end = item.get_infos(0), item.get_infos(-1)
        source = sources[start["offset"]]
        t = start["t"]
        stop = min(t + n_step, len(source))
        seen.add((start["offset"], t))
        assert end["t"] == stop
        np.testing.assert_array_equal(item.get_observations(0), source.get_observations(t))
        np.testing.assert_array_equal(item.get_observations(-1), source.get_observations(stop))
        assert item.get_actions(0) == source.get_actions(t)
        raw = source.get_rewards(slice(t, stop))
        expected = sum(GAMMA**k * r for k, r in enumerate(raw))
        assert item.get_rewards(0) == pytest.approx(expected)
        assert item.get_extra_model_outputs("n_step")[0] == stop - t
        assert item.get_extra_model_outputs("weights")[0] == 1.0
        at_end = stop == len(source)
        assert item.is_terminated == (at_end and source.is_terminated)
        assert item.is_truncated == (at_end and source.is_truncated)
    # Uniform over all 9 stored steps: 200 draws hit every one.
    assert len(seen) == 9


def test_sequences_fall_back_to_rllib(buffer: TransitionReplayBuffer) -> None:
    sampled = buffer.sample(
        num_items=4, n_step=1, batch_length_T=2, gamma=GAMMA, sample_episodes=True, lookback=0
    )
    assert sampled
    # RLlib's sequences: batch_length_T = 2 steps, 1 where a sequence hits its episode's end.
    assert all(1 <= len(item) <= 2 for item in sampled), [len(item) for item in sampled]


def _drawn_steps(buf: TransitionReplayBuffer, n: int = 50) -> list[tuple[float, int]]:
    sampled = buf.sample(num_items=n, n_step=1, gamma=GAMMA, sample_episodes=True)
    return [(item.get_infos(0)["offset"], item.get_infos(0)["t"]) for item in sampled]


def _filled(seed: int | None) -> TransitionReplayBuffer:
    buf = TransitionReplayBuffer(capacity=1000, seed=seed)
    buf.add([make_episode(5, terminated=True, offset=0.0)])
    buf.add([make_episode(4, terminated=False, offset=100.0)])
    return buf


def test_a_seeded_buffer_draws_the_same_transitions() -> None:
    assert _drawn_steps(_filled(3)) == _drawn_steps(_filled(3))
    assert _drawn_steps(_filled(3)) != _drawn_steps(_filled(4))


def test_the_state_carries_the_sampling_generator() -> None:
    original = _filled(3)
    _drawn_steps(original)  # advance the generator
    restored = TransitionReplayBuffer(capacity=1000, seed=99)
    restored.set_state(original.get_state())
    assert _drawn_steps(restored) == _drawn_steps(original)

"""One penalty path (:mod:`bidirpen_ray.penalty_inputs`, docs/method.md
"Where the penalty is computed").

The env wrapper's per-step p_t is the learner connector's p_t of the same episode, step for
step, in every unused-action mode (``reduce: sum``); with ``reduce: mean`` both give the same
Σ_t p_t = P_total, the running episode putting the whole mean on its last step. The input checks
name what is missing, and the specs carry exactly the schema's fields.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from ray.rllib.env.single_agent_episode import SingleAgentEpisode

from bidirpen_ray import info_keys, penalty_inputs
from bidirpen_ray.config import load_config
from bidirpen_ray.config.schema import PenaltyConfig
from bidirpen_ray.config.specs import learner_config_dict, learner_spec, learner_spec_for
from bidirpen_ray.connectors import episode_penalties
from bidirpen_ray.envs.penalty_wrapper import PenaltyRewardWrapper
from bidirpen_ray.envs.registry import make_env
from bidirpen_ray.specs import PenaltySpec

# Built by the schema, which holds every default and range check.
SPEC = PenaltyConfig(
    rho=0.5,
    omega_f=0.6,
    omega_r=0.4,
    omega_dev=0.7,
    omega_unused=0.3,
    c_unused=5.0,
    norm="squared",
    threshold=None,
    reduce="sum",
    unused_mode="off_reference",
    action_tolerance=0.25,
).spec()

Episode = tuple[list[dict[str, Any]], list[int], bool]


def grid_episode(seed: int, *, reverse: bool = False) -> Episode:
    """An episode of the 8x8 maze, 60 % optimal moves and 40 % random ones: its infos, actions
    and whether it ended (the goal, or the time limit).

    ``reverse`` re-tags every info as a reverse episode (only the tag enters the penalty: ω_R).
    """
    env = make_env("GridMaze-8x8-v0")
    rng = np.random.default_rng(seed)
    _, info = env.reset(seed=seed)
    infos, actions, done = [info], [], False
    while not done:
        optimal = np.flatnonzero(info[info_keys.OPTIMAL_ACTIONS])
        action = int(rng.choice(optimal) if rng.random() < 0.6 else rng.integers(8))
        _, _, terminated, truncated, info = env.step(action)
        infos.append(info)
        actions.append(action)
        done = terminated or truncated
    if reverse:
        infos = [{**i, info_keys.IS_REVERSE: True} for i in infos]
    return infos, actions, done


def step_path(spec: PenaltySpec, episode: Episode) -> list[penalty_inputs.StepShare]:
    """What the env wrapper computes, step by step (the T = 1 case)."""
    infos, actions, done = episode
    reference = penalty_inputs.reference_of(infos[0])
    running = penalty_inputs.RunningDeviation()
    out = []
    for t, action in enumerate(actions):
        step = penalty_inputs.step_inputs(
            spec,
            infos[t],
            infos[t + 1],
            action,
            discrete=True,
            reference=reference,
            ends_episode=done and t == len(actions) - 1,
        )
        out.append(penalty_inputs.step_share(spec, step, running))
    return out


def batch_path(spec: PenaltySpec, episodes: list[Episode]) -> penalty_inputs.BatchShares:
    """What the learner connector computes, on the padded batch of all episodes."""
    chunks = [
        penalty_inputs.episode_inputs(spec, infos, actions, discrete=True, ends_episode=done)
        for infos, actions, done in episodes
    ]
    return penalty_inputs.batch_shares(spec, chunks)


EPISODES = [grid_episode(seed, reverse=seed % 2 == 1) for seed in range(6)]


@pytest.mark.parametrize("unused_mode", ["off_reference", "coverage", "none"])
@pytest.mark.parametrize(("norm", "threshold"), [("squared", None), ("l2", 1.0)])
def test_per_step_penalty_is_the_batch_case_for_one_step(
    unused_mode: str, norm: str, threshold: float | None
) -> None:
    spec = SPEC.model_copy(
        update={"unused_mode": unused_mode, "norm": norm, "threshold": threshold}
    )
    shares = batch_path(spec, EPISODES)
    lengths = [len(actions) for _, actions, _ in EPISODES]
    assert len(set(lengths)) > 1  # the batch is padded: episodes of different lengths
    assert shares.is_reverse.tolist() == [False, True] * 3
    for b, episode in enumerate(EPISODES):
        steps = step_path(spec, episode)
        np.testing.assert_allclose(
            [s.penalty for s in steps], shares.per_step[b, : lengths[b]], rtol=1e-12, atol=0
        )
        np.testing.assert_array_equal(shares.per_step[b, lengths[b] :], 0.0)
    # Not a vacuous comparison: the random walks are penalised.
    assert shares.per_step.sum() > 1.0


def test_coverage_is_counted_once_at_the_episode_end() -> None:
    spec = SPEC.model_copy(update={"unused_mode": "coverage", "omega_dev": 0.0})
    infos, actions, done = EPISODES[0]
    assert done
    steps = step_path(spec, EPISODES[0])
    never_taken = 8 - len(set(actions))
    assert [s.unused for s in steps[:-1]] == [0.0] * (len(steps) - 1)
    assert steps[-1].unused == spec.c_unused * never_taken
    # The same chunk cut before its end carries no coverage term.
    open_chunk = batch_path(spec, [(infos[:-1], actions[:-1], False)])
    assert open_chunk.per_step.sum() == 0.0


def test_mean_reduce_gives_the_same_episode_total_on_both_paths() -> None:
    spec = SPEC.model_copy(update={"reduce": "mean", "unused_mode": "none"})
    shares = batch_path(spec, EPISODES)
    for b, episode in enumerate(EPISODES):
        steps = step_path(spec, episode)
        devs = [s.deviation for s in steps]
        assert devs[:-1] == [0.0] * (len(devs) - 1)  # all of the mean on the last step
        assert sum(s.penalty for s in steps) == pytest.approx(float(shares.per_step[b].sum()))
        assert devs[-1] == pytest.approx(float(shares.episode_deviation(spec)[b]))
    assert shares.per_step.sum() > 1.0


def test_continuous_off_reference_step_equals_batch() -> None:
    rng = np.random.default_rng(1)
    T = 7
    reference = tuple(map(tuple, rng.normal(size=(T + 1, 2)).tolist()))
    infos = [
        {
            info_keys.POSITION: rng.normal(size=2),
            info_keys.REFERENCE: reference,
            info_keys.ELAPSED_STEPS: k,
            info_keys.IS_REVERSE: False,
            info_keys.REFERENCE_ACTION: rng.uniform(-1, 1, size=3),
        }
        for k in range(T + 1)
    ]
    # a_t within ±0.4 of a*_t per dimension: some steps inside the ±0.25 box, some outside.
    actions = np.array([i[info_keys.REFERENCE_ACTION] for i in infos[:-1]])
    actions = actions + rng.uniform(-0.4, 0.4, size=(T, 3))
    penalty_inputs.check_infos(SPEC, infos[0], discrete=False)
    chunk = penalty_inputs.episode_inputs(SPEC, infos, actions, discrete=False, ends_episode=True)
    shares = penalty_inputs.batch_shares(SPEC, [chunk])
    running = penalty_inputs.RunningDeviation()
    steps = [penalty_inputs.step_share(SPEC, step, running) for step in chunk]
    np.testing.assert_allclose([s.penalty for s in steps], shares.per_step[0], rtol=1e-12)
    assert shares.unused is not None
    unused = [s.unused for s in steps]
    np.testing.assert_array_equal(unused, shares.unused[0])
    assert 0.0 < sum(unused) < SPEC.c_unused * T  # some steps inside the tolerance, some not


@pytest.mark.parametrize("unused_mode", ["off_reference", "coverage"])
def test_env_wrapper_and_learner_connector_agree(unused_mode: str) -> None:
    """The public ends of both placements on one episode: info p_t == episode_penalties' p_t."""
    spec = SPEC.model_copy(update={"unused_mode": unused_mode})
    env = PenaltyRewardWrapper(make_env("GridMaze-8x8-v0"), spec)
    rng = np.random.default_rng(5)
    obs, info = env.reset(seed=5)
    episode = SingleAgentEpisode(observations=[obs], infos=[info], len_lookback_buffer=0)
    done = False
    while not done:
        action = int(rng.integers(8))
        obs, reward, terminated, truncated, info = env.step(action)
        episode.add_env_step(
            obs, action, float(reward), infos=info, terminated=terminated, truncated=truncated
        )
        done = terminated or truncated
    episode = episode.to_numpy()
    in_env = [i[info_keys.STEP_PENALTY] for i in episode.get_infos()[1:]]
    on_learner, _ = episode_penalties([episode], spec)
    np.testing.assert_allclose(on_learner[0], in_env, rtol=1e-12, atol=0)
    raw = np.array([i[info_keys.RAW_REWARD] for i in episode.get_infos()[1:]])
    np.testing.assert_allclose(episode.get_rewards(), raw - spec.rho * np.array(in_env))
    assert sum(in_env) > 0.0


def base_info() -> dict[str, Any]:
    return dict(grid_episode(0)[0][0])


@pytest.mark.parametrize(
    ("unused_mode", "discrete", "drop", "message"),
    [
        ("none", True, info_keys.REFERENCE, "needs the env to report \\['reference'\\]"),
        ("none", True, info_keys.ELAPSED_STEPS, "\\['elapsed_steps'\\]"),
        ("off_reference", True, info_keys.OPTIMAL_ACTIONS, "'optimal_actions' \\(discrete"),
        ("off_reference", False, None, "'reference_action' \\(continuous"),
        ("coverage", False, None, "'coverage' needs a discrete action set"),
        ("coverage", True, info_keys.ACTIONS_TAKEN, "needs the env to report 'actions_taken'"),
    ],
)
def test_missing_inputs_are_named(
    unused_mode: str, discrete: bool, drop: str | None, message: str
) -> None:
    info = base_info()
    if drop is not None:
        del info[drop]
    spec = SPEC.model_copy(update={"unused_mode": unused_mode})
    with pytest.raises(ValueError, match=message):
        penalty_inputs.check_infos(spec, info, discrete=discrete)


def test_complete_infos_pass_every_mode() -> None:
    for unused_mode in ("off_reference", "coverage", "none"):
        spec = SPEC.model_copy(update={"unused_mode": unused_mode})
        penalty_inputs.check_infos(spec, base_info(), discrete=True)


def test_wrapper_refuses_a_plain_dict() -> None:
    with pytest.raises(TypeError, match="PenaltySpec"):
        PenaltyRewardWrapper(make_env("GridMaze-5x5-v0"), SPEC.model_dump())  # type: ignore[arg-type]


def test_penalty_spec_carries_every_schema_field() -> None:
    # The section is the spec plus the switch and β: each weight is declared once.
    assert issubclass(PenaltyConfig, PenaltySpec)
    # `enabled` is None-or-spec, β lives in LearnerSpec (it acts with the penalty off too).
    assert set(PenaltySpec.model_fields) == set(PenaltyConfig.model_fields) - {"enabled", "beta"}
    exp = load_config(None, ["penalty.enabled=true", "penalty.rho=0.25", "penalty.norm=squared"])
    spec = exp.penalty_spec()
    assert spec is not None
    assert type(spec) is PenaltySpec
    assert spec.model_dump() == exp.penalty.model_dump(exclude={"enabled", "beta"})
    assert load_config(None, []).penalty_spec() is None


def test_learner_spec_is_built_once_and_read_back() -> None:
    exp = load_config(None, ["algorithm.name=ppo_kl", "penalty.enabled=true"])
    spec = learner_spec(learner_config_dict(exp))
    assert spec == learner_spec_for(exp)
    assert spec.penalty == exp.penalty_spec()
    assert spec.beta == 0.1  # ppo_kl's default β, resolved by the schema
    assert spec.kl_target is not None
    with pytest.raises(ValueError, match="must be a LearnerSpec, got dict"):
        learner_spec({"bidirpen_learner_spec": {"beta": 0.1}})

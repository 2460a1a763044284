"""BidirRLPD's pieces without Ray: the batched critic ensemble, the continuous §VI.E policy term,
the transition table and symmetric batch composition (the losses: test_rlpd_losses.py)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch
from ray.rllib.core.columns import Columns
from ray.rllib.env.single_agent_episode import SingleAgentEpisode
from torch import nn

from bidirpen_ray import info_keys
from bidirpen_ray.algorithms.bidir_rlpd.torch.batched_ensemble import BatchedEnsembleMLP
from bidirpen_ray.algorithms.bidir_rlpd.transition_table import (
    REFERENCE_ACTION,
    TransitionTable,
    transition_columns,
)
from bidirpen_ray.algorithms.bidir_sac.policy_penalty import (
    continuous_sac_policy_penalty,
    squashed_gaussian_off_box_probability,
)
from bidirpen_ray.config.schema import PenaltyConfig
from bidirpen_ray.connectors.add_info_column_to_batch import IS_DEMO, IS_REVERSE


def _sequential_member(ensemble: BatchedEnsembleMLP, member: int) -> nn.Sequential:
    widths = [w.shape[1] for w in ensemble.weights] + [ensemble.weights[-1].shape[2]]
    layers: list[nn.Module] = []
    for i in range(len(widths) - 1):
        layers.append(nn.Linear(widths[i], widths[i + 1]))
        if i < len(widths) - 2:
            layers += [nn.LayerNorm(widths[i + 1]), nn.ReLU()]
    net = nn.Sequential(*layers)
    net.load_state_dict(ensemble.member_state(member))
    return net


def test_batched_ensemble_equals_its_members_run_one_by_one() -> None:
    torch.manual_seed(0)
    ensemble = BatchedEnsembleMLP(4, 5, [8, 8], 3, layer_norm=True)
    x = torch.randn(7, 5)
    out = ensemble(x)
    assert out.shape == (4, 7, 3)
    for member in range(4):
        torch.testing.assert_close(out[member], _sequential_member(ensemble, member)(x))
    # Members start different (independent init), so their disagreement is not zero.
    assert float((out[0] - out[1]).detach().abs().max()) > 1e-3


def test_detached_parameters_pass_gradient_to_the_input_only() -> None:
    torch.manual_seed(1)
    ensemble = BatchedEnsembleMLP(2, 3, [4], 1, layer_norm=True)
    x = torch.randn(5, 3, requires_grad=True)
    ensemble(x, detach_params=True).sum().backward()
    assert x.grad is not None
    assert float(x.grad.abs().sum()) > 0
    assert all(p.grad is None for p in ensemble.parameters())


@pytest.mark.parametrize("tol", [0.05, 0.3, 0.8])
def test_continuous_policy_term_matches_monte_carlo(tol: float) -> None:
    torch.manual_seed(2)
    batch, dim = 6, 3
    dist_inputs = torch.cat([torch.randn(batch, dim) * 0.8, torch.randn(batch, dim) - 0.5], -1)
    reference = torch.rand(batch, dim) * 1.9 - 0.95
    exact = squashed_gaussian_off_box_probability(dist_inputs, reference, tol)
    loc, log_std = dist_inputs.chunk(2, -1)
    samples = torch.tanh(loc + log_std.clamp(-5, 2).exp() * torch.randn(100_000, batch, dim))
    monte_carlo = ((samples - reference).abs().amax(-1) > tol).double().mean(0)
    # 100k samples: standard error <= 0.0016; 5 sigma.
    np.testing.assert_allclose(exact.numpy(), monte_carlo.numpy(), atol=0.008)


def test_continuous_policy_term_is_weighted_and_differentiable() -> None:
    penalty = PenaltyConfig(
        enabled=True, rho=0.1, omega_f=1.0, omega_r=0.5, omega_unused=0.3, c_unused=2.0
    ).spec()
    dist_inputs = torch.zeros(2, 4, requires_grad=True)
    reference = torch.zeros(2, 2)
    off = squashed_gaussian_off_box_probability(dist_inputs, reference, penalty.action_tolerance)
    term = continuous_sac_policy_penalty(dist_inputs, reference, torch.tensor([0.0, 1.0]), penalty)
    np.testing.assert_allclose(
        term.detach().numpy(),
        (0.1 * 0.3 * 2.0 * off * torch.tensor([1.0, 0.5])).detach().numpy(),
        rtol=1e-6,
    )
    term.sum().backward()
    assert dist_inputs.grad is not None
    # Narrowing σ towards a* = μ lowers the off-box mass: the log σ gradient is positive.
    assert bool((dist_inputs.grad[:, 2:] > 0).all())


def test_a_box_edge_on_the_action_bound_is_open() -> None:
    # a* at the upper bound: the mass above the bound's pre-image is inside, not outside.
    inside_edge = squashed_gaussian_off_box_probability(
        torch.tensor([[8.0, -3.0]]), torch.tensor([[1.0]]), tol=0.1
    )
    assert float(inside_edge) < 1e-3


def _episode(
    n: int, *, reverse: bool, demo: bool = False, terminated: bool = True, act_dim: int = 2
) -> SingleAgentEpisode:
    infos = [
        {
            info_keys.IS_REVERSE: reverse,
            info_keys.IS_DEMO: demo,
            info_keys.STEP_PENALTY: 0.1 * t,
            info_keys.REFERENCE_ACTION: np.full(act_dim, 0.01 * t, np.float32),
        }
        for t in range(n + 1)
    ]
    return SingleAgentEpisode(
        observations=[np.full(3, t, np.float32) for t in range(n + 1)],
        actions=[np.full(act_dim, -0.1 * t, np.float32) for t in range(n)],
        rewards=[float(t) for t in range(n)],
        infos=infos,
        terminated=terminated,
        truncated=not terminated,
        len_lookback_buffer=0,
    )


def test_transition_columns_read_each_step_once() -> None:
    columns = transition_columns(
        [_episode(3, reverse=True), _episode(2, reverse=False, terminated=False)],
        reference_action=2,
    )
    np.testing.assert_array_equal(columns[Columns.OBS][:, 0], [0, 1, 2, 0, 1])
    np.testing.assert_array_equal(columns[Columns.NEXT_OBS][:, 0], [1, 2, 3, 1, 2])
    np.testing.assert_array_equal(columns[Columns.REWARDS], [0, 1, 2, 0, 1])
    # Terminal only on the last step of a terminated episode; a truncation bootstraps.
    np.testing.assert_array_equal(columns[Columns.TERMINATEDS], [0, 0, 1, 0, 0])
    np.testing.assert_array_equal(columns[IS_REVERSE], [1, 1, 1, 0, 0])
    # p_t is the end info's; a*_t the start info's.
    np.testing.assert_allclose(columns["step_penalty"], [0.1, 0.2, 0.3, 0.1, 0.2])
    np.testing.assert_allclose(columns[REFERENCE_ACTION][:, 0], [0.0, 0.01, 0.02, 0.0, 0.01])


def test_missing_policy_term_input_is_named() -> None:
    episode = _episode(2, reverse=False)
    with pytest.raises(ValueError, match="optimal_actions"):
        transition_columns([episode], optimal_actions=4)


def test_transition_table_wraps_and_samples_what_it_holds() -> None:
    table = TransitionTable(4, seed=0)
    table.add({"x": np.arange(3.0), "y": np.arange(3)})
    table.add({"x": np.arange(3.0, 6.0), "y": np.arange(3, 6)})
    assert len(table) == 4
    sample = table.sample(200)
    assert set(sample["x"].tolist()) == {2.0, 3.0, 4.0, 5.0}  # 0 and 1 were overwritten
    np.testing.assert_array_equal(sample["x"], sample["y"].astype(float))
    with pytest.raises(ValueError, match="differ from the table"):
        table.add({"x": np.zeros(1)})
    # Oldest first, across the wrap.
    np.testing.assert_array_equal(table.sample_all()["x"], [2.0, 3.0, 4.0, 5.0])


def test_transition_table_state_round_trip_samples_the_same_rows() -> None:
    table = TransitionTable(6, seed=3)
    table.add({"x": np.arange(5.0), "y": np.arange(5)})
    table.sample(7)  # the rng has moved: its state must travel too
    restored = TransitionTable.from_state(table.get_state())
    assert (len(restored), restored.capacity, restored.added) == (5, 6, 5)
    np.testing.assert_array_equal(restored.sample(50)["x"], table.sample(50)["x"])
    # Across a wrap the rows come back oldest first; the next added row replaces the oldest.
    table.add({"x": np.arange(5.0, 8.0), "y": np.arange(5, 8)})
    restored = TransitionTable.from_state(table.get_state())
    np.testing.assert_array_equal(restored.sample_all()["x"], [2.0, 3.0, 4.0, 5.0, 6.0, 7.0])
    restored.add({"x": np.array([8.0]), "y": np.array([8])})
    np.testing.assert_array_equal(restored.sample_all()["x"], [3.0, 4.0, 5.0, 6.0, 7.0, 8.0])
    assert len(TransitionTable.from_state(TransitionTable(3).get_state())) == 0


class _Algo:
    """The two tables and settings ``BidirRLPD.symmetric_batch`` reads."""

    def __init__(self, demo_fraction: float, batch: int) -> None:
        from types import SimpleNamespace

        self.config = SimpleNamespace(
            rlpd=SimpleNamespace(demo_fraction=demo_fraction), total_train_batch_size=batch
        )
        self.online_table = TransitionTable(1000, seed=1)
        self.online_table.add(transition_columns([_episode(50, reverse=False)]))
        self.demo_table = TransitionTable(1000, seed=2)
        self.demo_table.add(transition_columns([_episode(40, reverse=False, demo=True)]))


@pytest.mark.parametrize(("fraction", "expected"), [(0.5, 16), (0.25, 8), (0.0, 0), (1.0, 32)])
def test_every_batch_holds_exactly_its_demo_share(fraction: float, expected: int) -> None:
    from bidirpen_ray.algorithms.bidir_rlpd.bidir_rlpd import BidirRLPD

    algo: Any = _Algo(fraction, 32)
    algo.demo_batch_size = lambda: BidirRLPD.demo_batch_size(algo)
    rows = BidirRLPD.symmetric_batch(algo, 5)
    assert len(rows[Columns.REWARDS]) == 5 * 32
    for k in range(5):
        assert rows[IS_DEMO][k * 32 : (k + 1) * 32].sum() == expected


def test_fractional_utd_carries_the_remainder() -> None:
    from types import SimpleNamespace

    from bidirpen_ray.algorithms.bidir_rlpd.bidir_rlpd import BidirRLPD

    settings = SimpleNamespace(utd_ratio=0.5)
    algo: Any = SimpleNamespace(config=SimpleNamespace(rlpd=settings), _update_credit=0.0)
    due = [BidirRLPD.updates_due(algo, 3) for _ in range(4)]
    assert due == [1, 2, 1, 2]  # 12 env steps x 0.5 = 6 updates
    settings.utd_ratio = 2.0
    assert BidirRLPD.updates_due(algo, 4) == 8


def test_deterministic_evaluation_action_is_the_squashed_mode() -> None:
    from ray.rllib.core.distribution.torch.torch_distribution import (
        TorchDiagGaussian,
        TorchSquashedGaussian,
    )

    from bidirpen_ray.evaluation import policy_action

    logits = torch.tensor([[2.0, -0.5, 0.3, 0.3]])
    squashed = TorchSquashedGaussian.from_logits(logits)
    torch.testing.assert_close(policy_action(squashed, True), torch.tanh(logits[:, :2]))
    # RLlib's own to_deterministic() is the pre-squash mean (outside [-1, 1] here).
    assert float(squashed.to_deterministic().sample()[0, 0]) == 2.0
    gaussian = TorchDiagGaussian.from_logits(logits)
    torch.testing.assert_close(policy_action(gaussian, True), logits[:, :2])
    assert policy_action(squashed, False).abs().max() <= 1.0


def test_stage_two_moves_the_stage_one_replay_into_the_offline_table() -> None:
    from types import SimpleNamespace

    from bidirpen_ray.algorithms.bidir_rlpd.bidir_rlpd import BidirRLPD

    algo: Any = _Algo(0.5, 32)
    algo.config.seed = 0
    algo._stage_two = False
    stage = SimpleNamespace(stage=1)
    algo.curriculum_callback = lambda: stage
    assert not BidirRLPD.maybe_enter_stage_two(algo)  # stage 1: nothing moves
    assert (len(algo.demo_table), len(algo.online_table)) == (40, 50)
    stage.stage = 2
    assert BidirRLPD.maybe_enter_stage_two(algo)
    assert len(algo.demo_table) == 90  # 40 demo rows + 50 stage-1 rows
    assert len(algo.online_table) == 0
    rows = algo.demo_table.sample_all()
    assert rows[IS_DEMO].sum() == 40  # the stage-1 rows keep their own (online) flag
    assert not BidirRLPD.maybe_enter_stage_two(algo)  # once only


def test_the_tolerance_box_keeps_its_probability_when_normalised_per_dimension() -> None:
    """An env box with unequal spans: P(‖a − a*‖_∞ > tol) in env units equals the normalised
    space's with one half-width per dimension (a single scalar would be wrong on all but one)."""
    from bidirpen_ray.algorithms.bidir_sac.policy_penalty import (
        normalised_reference_and_tolerance,
    )

    env_low, env_high = torch.tensor([-1.0, -4.0, 0.0]), torch.tensor([1.0, 4.0, 0.5])
    gen = torch.Generator().manual_seed(3)
    dist_inputs = torch.randn(6, 6, generator=gen) * 0.7
    reference = env_low + torch.rand(6, 3, generator=gen) * (env_high - env_low)
    tol = 0.2
    in_env_units = squashed_gaussian_off_box_probability(
        dist_inputs, reference, tol, env_low, env_high
    )
    unit_reference, unit_tol = normalised_reference_and_tolerance(reference, tol, env_low, env_high)
    assert unit_tol.tolist() == pytest.approx([0.2, 0.05, 0.8])
    normalised = squashed_gaussian_off_box_probability(dist_inputs, unit_reference, unit_tol)
    torch.testing.assert_close(normalised, in_env_units, rtol=1e-5, atol=1e-6)
    # The old scalar reading (tol · 2 / min span) differs: the check can fail.
    scalar = squashed_gaussian_off_box_probability(
        dist_inputs, unit_reference, float(unit_tol.min())
    )
    assert not torch.allclose(scalar, in_env_units, atol=1e-3)

"""The off-policy learners' shared gradient-step helpers: one finiteness check and foreach
Polyak averaging, against hand computations and RLlib's own formula. No Ray."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from bidirpen_ray.algorithms import optim_utils


def test_all_finite_sees_any_nan_or_inf() -> None:
    assert optim_utils.all_finite([torch.ones(3), torch.zeros(2, 2)])
    assert not optim_utils.all_finite([torch.ones(3), torch.tensor([1.0, math.inf])])
    assert not optim_utils.all_finite([torch.tensor([math.nan])])
    assert optim_utils.all_finite([])


def _params() -> dict[str, torch.Tensor]:
    return {"a": nn.Parameter(torch.zeros(2)), "b": nn.Parameter(torch.zeros(1))}


def test_finite_gradients_are_set_as_they_are() -> None:
    params = _params()
    grads = {"a": torch.tensor([1.0, -2.0]), "b": torch.tensor([3.0])}
    assert optim_utils.checked_gradients(params, grads, skip_non_finite=True)
    assert params["a"].grad is grads["a"]
    assert params["b"].grad is grads["b"]


def test_non_finite_gradients_are_zeroed_or_the_step_is_skipped() -> None:
    grads = {"a": torch.tensor([math.nan, -2.0]), "b": torch.tensor([3.0])}
    params = _params()
    assert optim_utils.checked_gradients(params, grads, skip_non_finite=False)
    assert params["a"].grad is not None
    torch.testing.assert_close(params["a"].grad, torch.tensor([0.0, -2.0]))
    torch.testing.assert_close(params["b"].grad, torch.tensor([3.0]))
    skipped = _params()
    assert not optim_utils.checked_gradients(skipped, grads, skip_non_finite=True)
    assert skipped["a"].grad is None
    assert skipped["b"].grad is None


class _Net(nn.Module):
    def __init__(self, value: float) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.full((2, 3), value))
        self.register_buffer("steps", torch.tensor(int(value)))


def test_polyak_lerp_moves_the_target_a_tau_share_towards_the_main_net() -> None:
    main, target = _Net(2.0), _Net(4.0)
    weight = target.weight
    optim_utils.polyak_lerp_(main, target, 0.25)
    torch.testing.assert_close(target.weight.detach(), torch.full((2, 3), 3.5))  # 4 + ¼ (2 − 4)
    assert target.weight is weight  # in place: optimizers and references keep the parameter
    assert int(target.steps) == 2  # an integer buffer is copied, not averaged
    torch.testing.assert_close(main.weight.detach(), torch.full((2, 3), 2.0))


@pytest.mark.parametrize("tau", [0.005, 0.3, 1.0])
def test_polyak_weighted_sum_rounds_as_rllib_does(tau: float) -> None:
    torch.manual_seed(0)
    main, target = nn.Linear(33, 17), nn.Linear(33, 17)
    # RLlib's update_target_network: τ · θ + (1 − τ) · θ' per state-dict tensor.
    expected = {
        k: tau * main.state_dict()[k] + (1 - tau) * v for k, v in target.state_dict().items()
    }
    optim_utils.polyak_weighted_sum_(main, target, tau)
    for name, value in target.state_dict().items():
        assert torch.equal(value, expected[name])
    # By hand: τ = 0.5 halves the way.
    a, b = _Net(2.0), _Net(4.0)
    optim_utils.polyak_weighted_sum_(a, b, 0.5)
    torch.testing.assert_close(b.weight.detach(), torch.full((2, 3), 3.0))

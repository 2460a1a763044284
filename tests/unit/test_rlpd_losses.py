"""RLPD's pure loss parts (docs/method.md §VI.B) against hand computations: the subset-min
ensemble target, the ensemble critic loss and the distillation term on the demo rows. No Ray in
the code under test (RLlib's squashed Gaussian is only handed in as the policy distribution)."""

from __future__ import annotations

import math

import pytest
import torch
from ray.rllib.core.distribution.torch.torch_distribution import TorchSquashedGaussian

from bidirpen_ray.algorithms.bidir_rlpd import losses as rlpd_losses
from bidirpen_ray.algorithms.bidir_sac.losses import DiscretePolicy, Transitions

LN = math.log


def _batch(actions: torch.Tensor, is_demo: list[bool] | None = None, **kw: object) -> Transitions:
    size = actions.shape[0]
    fields: dict[str, object] = {
        "actions": actions,
        "rewards": torch.ones(size),
        "terminateds": torch.zeros(size),
        "discount": 0.5,
        "is_demo": None if is_demo is None else torch.tensor(is_demo, dtype=torch.float32),
    }
    fields.update(kw)
    return Transitions(**fields)  # type: ignore[arg-type]


def test_subset_min_target_is_the_min_over_the_drawn_members() -> None:
    # E = 4 members, B = 3: hand-made values whose per-column minima differ by subset.
    q = torch.tensor(
        [
            [1.0, 5.0, 2.0],
            [3.0, 0.0, 4.0],
            [2.0, 2.0, -1.0],
            [0.5, 6.0, 3.0],
        ]
    )
    generator = torch.Generator().manual_seed(0)
    drawn = torch.randperm(4, generator=generator)[:2]
    expected = torch.minimum(q[drawn[0]], q[drawn[1]])
    got = rlpd_losses.subset_min_target(q, 2, torch.Generator().manual_seed(0))
    torch.testing.assert_close(got, expected)
    # All members: the plain minimum; one member: that member.
    torch.testing.assert_close(rlpd_losses.subset_min_target(q, 4), torch.tensor([0.5, 0.0, -1.0]))
    one = rlpd_losses.subset_min_target(q, 1)
    assert any(torch.equal(one, q[i]) for i in range(4))


def test_ensemble_critic_loss_is_the_mean_squared_error_over_heads_and_rows() -> None:
    q_taken = torch.tensor([[1.0, 2.0], [3.0, 4.0]])
    target = torch.tensor([2.0, 2.0])
    # (1, 0) and (1, 4): mean 1.5
    assert float(rlpd_losses.ensemble_critic_loss(q_taken, target)) == pytest.approx(1.5)
    weighted = rlpd_losses.ensemble_critic_loss(q_taken, target, torch.tensor([1.0, 0.0]))
    assert float(weighted) == pytest.approx(0.5)


def test_discrete_ensemble_critic_by_hand() -> None:
    """E = 2, B = 1, A = 2, M = E (the subset is every head, so the target is deterministic)."""
    q_all = torch.tensor([[[1.0, 2.0]], [[0.0, 5.0]]])
    target_next = torch.tensor([[[2.0, 4.0]], [[3.0, 1.0]]])  # min over heads: (2, 1)
    probs_next = torch.tensor([[0.25, 0.75]])
    policy = DiscretePolicy(probs_next, probs_next.log(), probs_next, probs_next.log())
    batch = _batch(torch.tensor([1]))
    alpha = torch.tensor([0.2])
    out = rlpd_losses.discrete_ensemble_critic_loss(
        q_all, target_next, policy, batch, alpha, subset_size=2, backup_entropy=False
    )
    y = 1.0 + 0.5 * (0.25 * 2.0 + 0.75 * 1.0)  # 1.625
    assert float(out.target) == pytest.approx(y)
    torch.testing.assert_close(out.q_taken, torch.tensor([[2.0], [5.0]]))
    assert float(out.loss) == pytest.approx(((2.0 - y) ** 2 + (5.0 - y) ** 2) / 2)
    # The entropy backup raises the target by α · H[π(·|s')] · γ.
    backed = rlpd_losses.discrete_ensemble_critic_loss(
        q_all, target_next, policy, batch, alpha, subset_size=2, backup_entropy=True
    )
    entropy = -(0.25 * LN(0.25) + 0.75 * LN(0.75))
    assert float(backed.target) == pytest.approx(y + 0.5 * 0.2 * entropy, rel=1e-6)


def test_continuous_ensemble_critic_by_hand() -> None:
    q_all = torch.tensor([[1.0, 0.0], [3.0, 2.0]])  # [E = 2, B = 2]
    target_next = torch.tensor([[4.0, 1.0], [2.0, 3.0]])  # min: (2, 1)
    batch = _batch(torch.zeros(2, 1), terminateds=torch.tensor([0.0, 1.0]))
    out = rlpd_losses.continuous_ensemble_critic_loss(
        q_all,
        target_next,
        torch.tensor([-1.0, -1.0]),
        batch,
        torch.tensor([0.5]),
        subset_size=2,
        backup_entropy=True,
    )
    # Row 0: 1 + 0.5 · (2 + 0.5); row 1 is terminal: 1.
    torch.testing.assert_close(out.target, torch.tensor([2.25, 1.0]))
    squared = [(1.0 - 2.25) ** 2, (0.0 - 1.0) ** 2, (3.0 - 2.25) ** 2, (2.0 - 1.0) ** 2]
    assert float(out.loss) == pytest.approx(sum(squared) / 4)


def test_distill_term_is_the_demo_rows_negative_log_likelihood() -> None:
    """§VI.B: β · mean over demo rows of −log π(a_demo|s), by hand for the tanh-Gaussian."""
    gen = torch.Generator().manual_seed(0)
    logits = torch.randn(4, 4, generator=gen)  # 2-dim actions: loc ‖ log_std
    actions = torch.tensor([[0.3, -0.5], [0.9, 0.1], [-0.2, 0.4], [0.0, 0.0]])
    batch = _batch(actions, [True, False, True, False])
    dist = TorchSquashedGaussian.from_logits
    loss = rlpd_losses.continuous_distill_loss(logits, batch, 0.5, dist)
    assert loss is not None
    loc, log_std = logits.chunk(2, -1)
    expected = []
    for row in (0, 2):
        u = torch.atanh(actions[row])
        normal = torch.distributions.Normal(loc[row], log_std[row].clamp(-20, 2).exp())
        logp = normal.log_prob(u).sum() - torch.log(1 - actions[row] ** 2).sum()
        expected.append(-logp)
    assert float(loss) == pytest.approx(0.5 * float(torch.stack(expected).mean()), rel=1e-4)

    # Only the location learns from the teacher: the scale gets no gradient.
    leaf = logits.clone().requires_grad_(True)
    pulled = rlpd_losses.continuous_distill_loss(leaf, batch, 0.5, dist)
    assert pulled is not None
    pulled.backward()
    assert leaf.grad is not None
    assert leaf.grad[[0, 2], :2].abs().sum() > 0
    assert float(leaf.grad[:, 2:].abs().sum()) == 0.0
    assert float(leaf.grad[[1, 3]].abs().sum()) == 0.0

    # The online rows do not enter: changing their logits leaves the loss as it is.
    other = logits.clone()
    other[[1, 3]] += 5.0
    again = rlpd_losses.continuous_distill_loss(other, batch, 0.5, dist)
    assert again is not None
    assert float(again) == pytest.approx(float(loss))


def test_distill_term_is_finite_on_the_action_bound_and_pulls_the_mode_to_the_demo() -> None:
    batch = _batch(torch.tensor([[1.0, -0.6]]), [True])  # a gripper command sits on 1
    logits = torch.zeros(1, 4, requires_grad=True)
    optimizer = torch.optim.Adam([logits], lr=0.05)
    for _ in range(300):
        loss = rlpd_losses.continuous_distill_loss(
            logits, batch, 0.5, TorchSquashedGaussian.from_logits
        )
        assert loss is not None
        assert torch.isfinite(loss)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    mode = torch.tanh(logits.detach()[0, :2])
    assert float(mode[0]) > 0.95
    assert float(mode[1]) == pytest.approx(-0.6, abs=0.05)


def test_distill_term_on_discrete_actions_is_the_cross_entropy() -> None:
    logits = torch.tensor([[2.0, 0.0, -1.0], [0.0, 0.0, 0.0], [0.5, 1.5, 0.0]])
    batch = _batch(torch.tensor([0, 2, 1]), [True, False, True])
    loss = rlpd_losses.discrete_distill_loss(torch.log_softmax(logits, -1), batch, 0.5)
    # −log softmax by hand for rows 0 (action 0) and 2 (action 1).
    row0 = -(2.0 - LN(math.exp(2.0) + 1.0 + math.exp(-1.0)))
    row2 = -(1.5 - LN(math.exp(0.5) + math.exp(1.5) + 1.0))
    assert loss is not None
    assert float(loss) == pytest.approx(0.5 * (row0 + row2) / 2, rel=1e-6)


def test_distill_term_is_off_without_weight_or_demo_rows() -> None:
    log_probs = torch.log_softmax(torch.zeros(2, 3), -1)
    actions = torch.tensor([0, 1])
    no_demo_rows = _batch(actions, [False, False])
    assert rlpd_losses.discrete_distill_loss(log_probs, no_demo_rows, 1.0) is None
    no_weight = _batch(actions, [True, False])
    assert rlpd_losses.discrete_distill_loss(log_probs, no_weight, 0.0) is None
    untagged = _batch(actions)
    assert rlpd_losses.discrete_distill_loss(log_probs, untagged, 1.0) is None

"""Cheap gradient steps for the off-policy learners: one finiteness check, foreach Polyak.

SAC, RLPD (docs/method.md §VI.B, §VI.E) and any learner with target networks (TD-MPC2's EMA Q
heads, §VI.D) share two steps of every update that RLlib 2.60 makes expensive on small networks
(measured with ``scripts/bench_sac_learner.py``, docs/benchmarks.md "SAC/RLPD update rate"):

* **Finiteness.** RLlib's ``TorchLearner.apply_gradients`` checks every gradient tensor with its
  own ``isfinite().all()`` -- one synchronising reduction per parameter, twice per optimizer.
  :func:`checked_gradients` decides for all of them with one check over the gradient norms (a
  norm is non-finite exactly when an entry is), keeping RLlib's meaning of
  ``torch_skip_nan_gradients``: off, non-finite entries become 0 (``torch.nan_to_num``) and the
  step goes on; on, the whole step is skipped.
* **Polyak averaging** ``θ' ← τ θ + (1 − τ) θ'``. RLlib's ``update_target_network`` builds a new
  state dict per call and loads it back; here the target tensors are updated in place by foreach
  kernels (one call per operation for all tensors). Two roundings of the same average exist, and
  each learner keeps the one its runs were made with, so a restructured run repeats its numbers:
  :func:`polyak_lerp_` (``torch._foreach_lerp_``, RLPD's) and :func:`polyak_weighted_sum_`
  (RLlib's ``τ · θ + (1 − τ) · θ'``, bit for bit; BidirSAC's).

Ray-free: the functions take torch modules, tensors and optimizers.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from typing import TypeVar

import torch
from torch import nn

logger = logging.getLogger(__name__)

#: A learner's parameter id (RLlib's ``ParamRef``: any hashable).
ParamId = TypeVar("ParamId")


def all_finite(tensors: Sequence[torch.Tensor]) -> bool:
    """Whether every entry of every tensor is finite, with one host synchronisation."""
    if not tensors:
        return True
    return bool(torch.isfinite(torch.stack(torch._foreach_norm(list(tensors)))).all())


def checked_gradients(
    params: Mapping[ParamId, torch.Tensor],
    gradients: Mapping[ParamId, torch.Tensor],
    *,
    skip_non_finite: bool,
) -> bool:
    """Set ``params[pid].grad`` from ``gradients`` after one finiteness check; whether the
    optimizers should step.

    Finite gradients are set as they are. Otherwise, with ``skip_non_finite`` nothing is set and
    the answer is False (the step is skipped); without it every gradient is set through
    ``torch.nan_to_num`` (NaN → 0, ±inf → the largest finite value), as RLlib does per tensor.
    """
    finite = all_finite(list(gradients.values()))
    if not finite and skip_non_finite:
        logger.warning("non-finite gradients: this gradient step is skipped")
        return False
    if not finite:
        logger.warning("non-finite gradients: their NaN/inf entries are set to finite values")
    for pid, grad in gradients.items():
        params[pid].grad = grad if finite else torch.nan_to_num(grad)
    return True


def _float_pairs(
    main_net: nn.Module, target_net: nn.Module
) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Matching (main, target) floating-point tensors of the two state dicts, by name; any
    other tensor (an integer buffer) is copied from main to target."""
    main_state = main_net.state_dict()
    mains, targets = [], []
    for name, target in target_net.state_dict().items():
        if target.is_floating_point():
            mains.append(main_state[name])
            targets.append(target)
        else:
            target.copy_(main_state[name])
    return mains, targets


def polyak_lerp_(main_net: nn.Module, target_net: nn.Module, tau: float) -> None:
    """θ' ← θ' + τ (θ − θ') for every floating tensor of ``target_net``, in place, as one
    ``torch._foreach_lerp_`` (RLPD's target ensemble)."""
    with torch.no_grad():
        mains, targets = _float_pairs(main_net, target_net)
        torch._foreach_lerp_(targets, mains, tau)


def polyak_weighted_sum_(main_net: nn.Module, target_net: nn.Module, tau: float) -> None:
    """θ' ← τ θ + (1 − τ) θ' for every floating tensor of ``target_net``, in place, rounded as
    RLlib's ``update_target_network`` rounds it (each product, then their sum), with three
    foreach calls instead of a new state dict (BidirSAC's twin targets)."""
    with torch.no_grad():
        mains, targets = _float_pairs(main_net, target_net)
        scaled_main = torch._foreach_mul(mains, tau)
        torch._foreach_mul_(targets, 1 - tau)
        torch._foreach_add_(targets, scaled_main)

"""One gradient step of an RLlib learner split into RLlib's phases, next to the plain update's.

:func:`rllib_breakdown` wraps the learner's methods (and RLlib's ``update_target_network``, the
``MetricsLogger`` calls) with timers and reports exclusive and inclusive ms per gradient step;
:func:`side_by_side` lines them up with the :data:`~sac_bench.timing.PHASE` labels of
:func:`~sac_bench.plain.sac_update`. Also timed: RLlib's ``isfinite`` gradient checks and its
``state_dict`` Polyak against one ``torch._foreach_lerp_``.
"""

from __future__ import annotations

import sys
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import torch

from .learners import RLlibLearner
from .plain import Batch, PlainSAC, sac_update
from .timing import CLOCK, PHASE, Case

#: What the breakdown times: (key, label). Learner methods unless noted; ``forward_train`` is the
#: module's, ``update_target_network`` RLlib's Polyak function (``state_dict`` arithmetic and
#: ``load_state_dict``), ``reduce``/``log`` the learner's ``MetricsLogger`` (``log`` = every
#: ``log_value``/``log_dict`` call, wherever it happens).
PHASES: tuple[tuple[str, str], ...] = (
    ("update", "Learner.update"),
    ("before_gradient_based_update", "before_gradient_based_update"),
    ("_make_batch_if_necessary", "batch: connector pipeline / numpy->torch"),
    ("_update", "in-graph update (_update)"),
    ("_compute_off_policyness", "off-policyness stats"),
    ("forward_train", "forward_train"),
    ("compute_losses", "compute_losses"),
    ("compute_gradients", "compute_gradients (backward passes)"),
    ("postprocess_gradients", "postprocess_gradients"),
    ("apply_gradients", "apply_gradients (isfinite checks + Adam)"),
    ("update_target_network", "Polyak: update_target_network"),
    ("_log_metrics", "Prometheus step counters"),
    ("_log_steps_trained_metrics", "steps-trained metrics"),
    ("after_gradient_based_update", "after_gradient_based_update"),
    ("reduce", "metrics.reduce()"),
    ("log", "metrics.log_value / log_dict"),
)


class PhaseTimer:
    """Inclusive and exclusive seconds and the calls of wrapped callables (attributes of an
    instance or module globals; undone by :meth:`restore`). Exclusive time leaves out the
    time of wrapped calls nested inside, so exclusive times add up to the wrapped total."""

    def __init__(self) -> None:
        self.inclusive: dict[str, float] = defaultdict(float)
        self.exclusive: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self._stack: list[float] = []
        self._undo: list[Callable[[], None]] = []

    def wrap(self, owner: Any, attr: str, key: str | None = None) -> None:
        original = getattr(owner, attr)
        name = key or attr

        def timed(*a: Any, **kw: Any) -> Any:
            self.calls[name] += 1
            self._stack.append(0.0)
            tick = CLOCK.now()
            try:
                return original(*a, **kw)
            finally:
                elapsed = CLOCK.now() - tick
                nested = self._stack.pop()
                self.inclusive[name] += elapsed
                self.exclusive[name] += elapsed - nested
                if self._stack:
                    self._stack[-1] += elapsed

        own = vars(owner)
        had, previous = attr in own, own.get(attr)
        setattr(owner, attr, timed)

        def undo() -> None:
            if had:
                setattr(owner, attr, previous)
            else:
                delattr(owner, attr)

        self._undo.append(undo)

    def restore(self) -> None:
        for undo in reversed(self._undo):
            undo()
        self._undo.clear()


def rllib_breakdown(rl: RLlibLearner, call: Case, updates: int, warmup: int) -> dict[str, Any]:
    """ms per gradient step of our training path's call (``call``), split into :data:`PHASES`.

    Polyak is timed where RLlib's ``update_target_network`` is called from: the module global
    of every class in the learner's MRO that imports it (``DQNLearner``'s); a learner with its
    own Polyak step has it inside the phase that calls it.

    Raises:
        RuntimeError: the target networks did not move (then the timing is of a learner that
            skips its Polyak step, e.g. under a non-increasing env-step count).
    """
    learner = rl.learner
    call.block(warmup)
    timer = PhaseTimer()
    for key, _ in PHASES:
        if key not in ("forward_train", "update_target_network", "reduce", "log"):
            timer.wrap(learner, key)
    timer.wrap(learner.module, "forward_train")
    owners = {sys.modules[c.__module__] for c in type(learner).__mro__}
    for owner in owners:
        if callable(vars(owner).get("update_target_network")):
            timer.wrap(owner, "update_target_network")
    timer.wrap(learner.metrics, "reduce")
    for attr in ("log_value", "log_dict"):
        timer.wrap(learner.metrics, attr, key="log")
    module = learner.module[next(iter(learner.module.keys()))]
    pairs = module.get_target_network_pairs()
    before = [p.detach().clone() for _, target in pairs for p in target.parameters()]
    try:
        total = call.block(updates)
    finally:
        timer.restore()
    after = [p.detach() for _, target in pairs for p in target.parameters()]
    if all(torch.equal(a, b) for a, b in zip(after, before, strict=True)):
        raise RuntimeError(f"the target networks did not move in {updates} update calls")
    steps = updates * call.steps_per_call
    syncs = timer.calls["update_target_network"]

    def per_step(table: dict[str, float]) -> dict[str, float]:
        return {k: 1000 * v / steps for k, v in table.items()}

    return {
        "total": 1000 * total / steps,
        "inclusive": per_step(timer.inclusive),
        "exclusive": per_step(timer.exclusive),
        "target_syncs_per_step": syncs / steps / len(pairs),
        "isfinite": 1000 * isfinite_cost(learner),
        "lerp": 1000 * lerp_cost(learner),
    }


def isfinite_cost(learner: Any, repeats: int = 20) -> float:
    """Seconds of the ``isfinite(grad).all()`` checks ``TorchLearner.apply_gradients`` runs per
    update (once per gradient, then once per parameter of each optimizer before ``step``)."""
    grads = [p.grad for p in learner._params.values() if p.grad is not None]
    tick = CLOCK.now()
    for _ in range(repeats):
        for _ in range(2):
            for g in grads:
                bool(torch.isfinite(g).all())
    return (CLOCK.now() - tick) / repeats


def lerp_cost(learner: Any, repeats: int = 20) -> float:
    """Seconds of the same Polyak step as one ``torch._foreach_lerp_`` over the target pairs."""
    from ray.rllib.core import DEFAULT_MODULE_ID

    module = learner.module[DEFAULT_MODULE_ID]
    pairs = module.get_target_network_pairs()
    main = [p.detach() for m, _ in pairs for p in m.state_dict().values()]
    target = [p.detach().clone() for _, t in pairs for p in t.state_dict().values()]
    tick = CLOCK.now()
    for _ in range(repeats):
        torch._foreach_lerp_(target, main, 0.005)
    return (CLOCK.now() - tick) / repeats


def plain_phases(sac: PlainSAC, batch: Batch, updates: int) -> dict[str, float]:
    """ms per update of each :data:`PHASE` of :func:`sac_update` (continuing ``sac``'s steps)."""
    PHASE.seconds = {}
    try:
        for step in range(updates):
            sac_update(sac, batch, step)
        return {k: 1000 * v / updates for k, v in PHASE.seconds.items()}
    finally:
        PHASE.seconds = None


#: Side-by-side rows: (label, RLlib phase keys (exclusive times), plain phase keys).
SIDE_BY_SIDE: tuple[tuple[str, tuple[str, ...], tuple[str, ...]], ...] = (
    ("batch: connector pipeline / conversion", ("_make_batch_if_necessary",), ()),
    (
        "forward + losses",
        ("_compute_off_policyness", "forward_train", "compute_losses"),
        ("critic target", "critic forward + loss", "actor forward + loss"),
    ),
    ("backward", ("compute_gradients",), ("critic backward", "actor backward")),
    (
        "optimizer steps (RLlib: + isfinite checks)",
        ("postprocess_gradients", "apply_gradients"),
        ("critic adam", "actor adam"),
    ),
    ("temperature α (plain: own fwd/bwd/step)", (), ("alpha",)),
    ("Polyak targets", ("update_target_network",), ("polyak",)),
    (
        "metrics: log calls, reduce, counters",
        (
            "log",
            "reduce",
            "_log_metrics",
            "_log_steps_trained_metrics",
            "before_gradient_based_update",
            "after_gradient_based_update",
        ),
        (),
    ),
    ("rest: Learner.update, _update, iterator", ("update", "_update"), ()),
)


def side_by_side(rllib: dict[str, Any], plain_ms: dict[str, float]) -> list[dict[str, Any]]:
    """The RLlib breakdown (exclusive ms per gradient step) next to the plain update's phases;
    the LearnerGroup row is what no wrapped call covers."""
    exclusive = rllib["exclusive"]
    rows: list[dict[str, Any]] = [
        {
            "phase": label,
            "rllib_ms": sum(exclusive.get(k, 0.0) for k in ours),
            "plain_ms": sum(plain_ms.get(k, 0.0) for k in theirs),
        }
        for label, ours, theirs in SIDE_BY_SIDE
    ]
    named = sum(r["rllib_ms"] for r in rows)
    rows.append(
        {"phase": "LearnerGroup.update itself", "rllib_ms": rllib["total"] - named, "plain_ms": 0.0}
    )
    rows.append({"phase": "total", "rllib_ms": rllib["total"], "plain_ms": sum(plain_ms.values())})
    return rows

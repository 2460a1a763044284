"""The GEMM floor: an update's matrix-product and convolution ops, captured and replayed alone.

:func:`capture` runs a callable once under ``torch.profiler.profile(record_shapes=True)`` and
keeps every GEMM-class op event (:data:`GEMM_OPS`) with its recorded input shapes, strides,
dtypes and non-tensor arguments, forward and backward alike. Only the *outermost* such event of a
call chain counts: ``aten::linear`` and ``aten::matmul`` are not GEMM ops here, so their
``aten::addmm`` / ``aten::mm`` / ``aten::bmm`` children are what is kept, and an
``aten::convolution`` is kept while its ``aten::_convolution`` / ``aten::mkldnn_convolution``
children are not counted again (``aten::conv1d`` and ``aten::conv_transpose1d`` reach the kernel
through ``aten::convolution``; their gradients through ``aten::convolution_backward``).

:class:`Replay` makes random tensors of those shapes, strides and dtypes once (by default one
per distinct layout, shared by the ops that take it) and calls the same ``torch.ops.aten``
overloads on them, in the captured order, under ``no_grad``: what one update's GEMMs cost with
nothing else around them. Its FLOPs come from ``torch.utils.flop_counter``
(ops it has no formula for count 0 FLOPs and are listed by :func:`summary`).
"""

from __future__ import annotations

import collections
import dataclasses
from collections.abc import Callable
from typing import Any

import torch
from torch.profiler import ProfilerActivity, profile
from torch.utils.flop_counter import FlopCounterMode

#: Op names (profiler spelling) counted as GEMM-class. ``aten::linear``/``aten::matmul``/
#: ``aten::conv1d`` are absent on purpose: they dispatch to the ops below.
GEMM_OPS = frozenset(
    {
        "aten::mm",
        "aten::addmm",
        "aten::_addmm_activation",
        "aten::bmm",
        "aten::baddbmm",
        "aten::addbmm",
        "aten::mv",
        "aten::addmv",
        "aten::dot",
        "aten::convolution",
        "aten::_convolution",
        "aten::mkldnn_convolution",
        "aten::convolution_backward",
    }
)

#: Profiler dtype strings → torch dtypes (anything else is a non-tensor argument).
DTYPES = {
    "float": torch.float32,
    "double": torch.float64,
    "c10::Half": torch.float16,
    "c10::BFloat16": torch.bfloat16,
    "long int": torch.int64,
    "int": torch.int32,
    "bool": torch.bool,
}


@dataclasses.dataclass(frozen=True)
class TensorArg:
    """A recorded tensor input: shape, strides, dtype (rebuilt as random data)."""

    shape: tuple[int, ...]
    strides: tuple[int, ...]
    dtype: torch.dtype

    def make(self) -> torch.Tensor:
        """Random data laid out as recorded (views with stride 0 or transposes included)."""
        if 0 in self.shape:
            return torch.empty(self.shape, dtype=self.dtype)
        extent = 1 + sum((n - 1) * s for n, s in zip(self.shape, self.strides, strict=True))
        if self.dtype.is_floating_point:
            base = torch.randn(extent, dtype=self.dtype)
        else:
            base = torch.zeros(extent, dtype=self.dtype)
        return base.as_strided(self.shape, self.strides)


@dataclasses.dataclass(frozen=True)
class GemmOp:
    """One captured GEMM-class call: ``torch.ops.aten.<name>.<overload>`` and its arguments
    (:class:`TensorArg` for tensors, the recorded value otherwise), in schema order."""

    name: str
    overload: str
    args: tuple[Any, ...]

    def packet(self) -> Any:
        base = self.name.removeprefix("aten::")
        return getattr(getattr(torch.ops.aten, base), self.overload or "default")


def _is_outermost(event: Any) -> bool:
    parent = event.cpu_parent
    while parent is not None:
        if parent.name in GEMM_OPS:
            return False
        parent = parent.cpu_parent
    return True


def _op_of(event: Any) -> GemmOp:
    strides = getattr(event, "structured_input_strides", None) or [[] for _ in event.input_shapes]
    args: list[Any] = []
    for i, (shape, dtype) in enumerate(zip(event.input_shapes, event.input_dtypes, strict=True)):
        if dtype in DTYPES:
            stride = list(strides[i]) if i < len(strides) and strides[i] else None
            if stride is None or len(stride) != len(shape):  # not recorded: contiguous
                stride = list(torch.empty(shape, device="meta").stride())
            args.append(TensorArg(tuple(shape), tuple(stride), DTYPES[dtype]))
        else:
            args.append(event.concrete_inputs[i] if i < len(event.concrete_inputs) else None)
    return GemmOp(event.name, event.overload_name, tuple(args))


def capture(fn: Callable[[], Any]) -> list[GemmOp]:
    """The outermost GEMM-class ops of one call of ``fn``, in the order they ran."""
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        fn()
    events = sorted(
        (e for e in prof.events() if e.name in GEMM_OPS and _is_outermost(e)),
        key=lambda e: e.time_range.start,
    )
    return [_op_of(e) for e in events]


class Replay:
    """The captured ops on random tensors of the recorded layout, called back to back.

    ``share``: one tensor per distinct (shape, strides, dtype), as an update reuses its weights
    and activations between forward and backward (a working set near the update's own);
    otherwise every input is a tensor of its own (colder caches, a higher floor).
    """

    def __init__(self, ops: list[GemmOp], *, share: bool = True) -> None:
        self.ops = ops
        self.calls: list[tuple[Any, list[Any], dict[str, Any]]] = []
        pool: dict[TensorArg, torch.Tensor] = {}
        for op in ops:
            packet = op.packet()
            schema = packet._schema.arguments
            args: list[Any] = []
            kwargs: dict[str, Any] = {}
            for spec, value in zip(schema, op.args, strict=False):
                if isinstance(value, TensorArg):
                    value = pool.setdefault(value, value.make()) if share else value.make()
                if spec.kwarg_only:
                    kwargs[spec.name] = value
                else:
                    args.append(value)
            self.calls.append((packet, args, kwargs))

    def __call__(self) -> None:
        with torch.no_grad():
            for packet, args, kwargs in self.calls:
                packet(*args, **kwargs)

    def flops(self) -> int:
        """FLOPs of one replay (``torch.utils.flop_counter``'s formulas)."""
        counter = FlopCounterMode(display=False)
        with counter:
            self()
        return int(counter.get_total_flops())


def summary(ops: list[GemmOp], flops: int, per: int) -> dict[str, Any]:
    """Per update (``per`` updates captured): op counts by name, GFLOP, ops without a formula."""
    counts = collections.Counter(op.name for op in ops)
    known = {"aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm"}
    known |= {"aten::convolution", "aten::_convolution", "aten::convolution_backward"}
    return {
        "ops_per_update": len(ops) / per,
        "by_op": {k: v / per for k, v in sorted(counts.items())},
        "gflop_per_update": flops / per / 1e9,
        "no_flop_formula": sorted(set(counts) - known),
    }

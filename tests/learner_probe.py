"""A probe installed inside a Learner (local or a remote actor) that records what it trains on.

`install(learner)` puts two ConnectorV2 pieces around the learner's whole connector pipeline:

* `RecordEpisodesIn` (first): copies of the episodes exactly as they reached the learner --
  infos, actions, rewards, flags -- before any of our pieces touched them;
* `RecordBatchOut` (last): the module batch the loss sees -- rewards, loss mask, value targets
  (and the value estimates GAE bootstrapped from), cost value targets and cost values.

`records(learner)` returns them. Both functions run through `LearnerGroup.foreach_learner`, so on
a remote learner they execute in the learner actor; the module is registered with Ray's
cloudpickle *by value* because Ray workers cannot import `tests/`.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np
import ray.cloudpickle
import torch
from ray.rllib.connectors.connector_v2 import ConnectorV2
from ray.rllib.core import DEFAULT_MODULE_ID
from ray.rllib.core.columns import Columns
from ray.rllib.evaluation.postprocessing import Postprocessing

from bidirpen_ray.connectors.cost_advantage_estimation import COST_VALUE_TARGETS

ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])

_ATTRIBUTE = "_bidirpen_probe_records"


def _numpy(value: Any) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().numpy()
    return np.asarray(value)


class RecordEpisodesIn(ConnectorV2):
    """Start a record: the received episodes, copied (the pipeline may rewrite them)."""

    def __init__(self, sink: list[dict[str, Any]], **kwargs: Any) -> None:
        super().__init__(None, None, **kwargs)
        self.sink = sink

    def __call__(self, *, rl_module: Any, batch: Any, episodes: Any, **kwargs: Any) -> Any:
        received = []
        for ep in self.single_agent_episode_iterator(episodes, agents_that_stepped_only=False):
            received.append(
                {
                    "infos": list(ep.get_infos()),
                    "actions": np.array(ep.get_actions(), copy=True),
                    "rewards": np.array(ep.get_rewards(), dtype=np.float64, copy=True),
                    "terminated": bool(ep.is_terminated),
                    "rewards_writeable": bool(np.asarray(ep.rewards.data).flags.writeable),
                }
            )
        self.sink.append({"episodes": received})
        return batch


class RecordBatchOut(ConnectorV2):
    """Complete the record: the columns of the default module's batch."""

    def __init__(self, sink: list[dict[str, Any]], **kwargs: Any) -> None:
        super().__init__(None, None, **kwargs)
        self.sink = sink

    def __call__(self, *, rl_module: Any, batch: Any, episodes: Any, **kwargs: Any) -> Any:
        module_batch = batch[DEFAULT_MODULE_ID]
        module = rl_module[DEFAULT_MODULE_ID]
        out: dict[str, np.ndarray] = {}
        for column in (
            Columns.REWARDS,
            Columns.LOSS_MASK,
            Columns.TERMINATEDS,
            Columns.TRUNCATEDS,
            Postprocessing.VALUE_TARGETS,
            COST_VALUE_TARGETS,
        ):
            if column in module_batch:
                out[column] = _numpy(module_batch[column])
        with torch.no_grad():
            # The same weights GAE used: nothing is updated inside the pipeline.
            if Postprocessing.VALUE_TARGETS in module_batch:
                out["values"] = _numpy(module.compute_values(module_batch))
            if COST_VALUE_TARGETS in module_batch:
                out["cost_values"] = _numpy(module.compute_cost_values(module_batch))
        self.sink[-1]["batch"] = out
        return batch


def install(learner: Any) -> bool:
    """Wrap ``learner``'s connector pipeline with the two recorders; True if installed."""
    sink: list[dict[str, Any]] = []
    setattr(learner, _ATTRIBUTE, sink)
    pipeline = learner._learner_connector
    pipeline.prepend(RecordEpisodesIn(sink))
    pipeline.append(RecordBatchOut(sink))
    return True


def records(learner: Any) -> list[dict[str, Any]]:
    """The complete records so far (one per learner-connector call)."""
    return [r for r in getattr(learner, _ATTRIBUTE, []) if "batch" in r]


def install_batch_recorder(learner: Any) -> bool:
    """Record the module batch of every ``update(batch=...)`` call -- the path of algorithms that
    build their train batches themselves (BidirRLPD's transition tables): no episodes reach the
    learner, so the connector recorders above never fire. Records ``{"episodes": [], "batch":
    {...}}`` with the batch's observations, actions, rewards and demo flags."""
    sink: list[dict[str, Any]] = getattr(learner, _ATTRIBUTE, None) or []
    setattr(learner, _ATTRIBUTE, sink)
    original = learner.update

    def update(*args: Any, **kwargs: Any) -> Any:
        batch = kwargs.get("batch")
        data = kwargs.get("training_data")
        if batch is None and data is not None:
            data.solve_refs()
            batch = data.batch
        if batch is not None:
            module_batch = batch.policy_batches[DEFAULT_MODULE_ID]
            sink.append(
                {
                    "episodes": [],
                    "batch": {
                        column: _numpy(module_batch[column]).copy()
                        for column in (Columns.OBS, Columns.ACTIONS, Columns.REWARDS, "is_demo")
                        if column in module_batch
                    },
                }
            )
        return original(*args, **kwargs)

    learner.update = update
    return True

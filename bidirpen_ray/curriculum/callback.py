"""The RLlib callback that drives the curricula from the driver (bidirectional learning, §III.C).

The driver holds the master :class:`~bidirpen_ray.curriculum.reverse.ReverseCurriculum` and
:class:`~bidirpen_ray.curriculum.forward.ForwardCurriculum`. After every training iteration
(``on_train_result``) :class:`CurriculumCallback`

1. collects the finished episodes' outcomes from every EnvRunner's
   :class:`~bidirpen_ray.curriculum.reset_wrapper.CurriculumResetWrapper` (through
   ``VectorEnv.call``, which reaches each sub-env under any wrappers);
2. records them in the master curricula (reverse: the frontier rule at t_i; forward: PLR scores);
3. pushes the new state to every EnvRunner (``foreach_env_runner``), and again to recreated
   EnvRunners (``on_env_runners_recreated``), so a restarted runner resumes from the frontier;
4. writes the progress into the result under ``env_runners/curriculum/...``.

The master state also goes into the run's checkpoints (:meth:`CurriculumCallback.state_dict`,
written by ``training.TrainingRun.save``), so a resumed trial goes on from the frontier it had
reached instead of restarting every t_i at the demo's end.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Any

from ray.rllib.callbacks.callbacks import RLlibCallback

from bidirpen_ray import metrics
from bidirpen_ray.curriculum.forward import ForwardCurriculum
from bidirpen_ray.curriculum.reverse import ReverseCurriculum
from bidirpen_ray.curriculum.starts import FORWARD, REVERSE, STAGED, build_curricula
from bidirpen_ray.demos.maniskill_format import load_demos
from bidirpen_ray.specs import CurriculumSpec

logger = logging.getLogger(__name__)

#: ``env_config`` key of the :class:`~bidirpen_ray.specs.CurriculumSpec` (set by
#: ``config.bridge.env_config_for``; None without a curriculum wrapper).
CURRICULUM_KEY = "curriculum"


def _vector_env(env_runner: Any) -> Any:
    """The runner's Sync/AsyncVectorEnv (RLlib's vector wrappers do not forward ``call``)."""
    env = getattr(env_runner, "env", None)
    return None if env is None else env.unwrapped


def _pop_outcomes(env_runner: Any) -> list[dict[str, Any]]:
    env = _vector_env(env_runner)
    if env is None:
        return []
    return [o for sub in env.call("pop_curriculum_outcomes") for o in sub]


def _load_state(env_runner: Any, state: Mapping[str, Any]) -> None:
    env = _vector_env(env_runner)
    if env is not None:
        env.call("load_curriculum_state", dict(state))


#: Key of the episode count in :meth:`CurriculumCallback.state_dict`.
_EPISODES_RECORDED = "episodes_recorded"


def curriculum_callback(algorithm: Any) -> CurriculumCallback | None:
    """The algorithm's :class:`CurriculumCallback` on the driver (None without a curriculum).

    RLlib keeps one callback object or a list of them (``AlgorithmConfig.callbacks`` given a
    list); the curriculum's is the one whose curricula were built (``on_algorithm_init``).
    """
    callbacks = algorithm.callbacks
    for callback in callbacks if isinstance(callbacks, list) else [callbacks]:
        if isinstance(callback, CurriculumCallback) and callback.reverse is not None:
            return callback
    return None


class CurriculumCallback(RLlibCallback):
    """Advance the reverse and forward curricula on the driver and broadcast their state."""

    def __init__(self) -> None:
        super().__init__()
        self.reverse: ReverseCurriculum | None = None
        self.forward: ForwardCurriculum | None = None
        self._forward_seeds: frozenset[int] = frozenset()
        self._bidirectional = False
        #: RFCL's two stages (``curriculum.schedule: staged``) instead of the λ mixture.
        self.staged = False
        self.episodes_recorded = 0

    def on_algorithm_init(
        self, *, algorithm: Any, metrics_logger: Any = None, **kwargs: Any
    ) -> None:
        spec: CurriculumSpec | None = (algorithm.config.env_config or {}).get(CURRICULUM_KEY)
        if spec is None:
            return
        demos = load_demos(spec.demos, count=spec.num_demos)
        lengths = tuple(t.length for t in demos.trajectories)
        self.reverse, self.forward = build_curricula(spec, lengths)
        self._forward_seeds = frozenset(self.forward.seeds)
        self._bidirectional = spec.bidirectional
        self.staged = spec.bidirectional and spec.schedule == STAGED
        self._broadcast(algorithm.env_runner_group)

    def on_env_runners_recreated(
        self, *, algorithm: Any, env_runner_group: Any, env_runner_indices: list[int], **kwargs: Any
    ) -> None:
        if self.reverse is None:
            return
        state = self._state()
        env_runner_group.foreach_env_runner(
            lambda er: _load_state(er, state),
            remote_worker_ids=env_runner_indices,
            local_env_runner=False,
        )
        logger.info("curriculum state pushed to recreated EnvRunners %s", env_runner_indices)

    def on_train_result(
        self, *, algorithm: Any, metrics_logger: Any = None, result: dict[str, Any], **kwargs: Any
    ) -> None:
        if self.reverse is None or self.forward is None:
            return
        group = algorithm.env_runner_group
        gathered = group.foreach_env_runner(_pop_outcomes, local_env_runner=True)
        moved = 0
        for outcome in (o for batch in gathered for o in batch):
            self.episodes_recorded += 1
            if outcome["direction"] == REVERSE:
                update = self.reverse.record(
                    outcome["demo_id"], outcome["start_index"], outcome["success"]
                )
                moved += int(update.moved)
            elif (
                outcome["direction"] == FORWARD
                and self._bidirectional
                and outcome["seed"] in self._forward_seeds
            ):
                self.forward.record(outcome["seed"], outcome["episode_return"], outcome["success"])
        self._broadcast(group)
        runners = result.setdefault(metrics.ENV_RUNNERS, {})
        for key, value in self.progress().items():
            runners[f"{metrics.CURRICULUM_PREFIX}{key}"] = value
        runners[f"{metrics.CURRICULUM_PREFIX}{metrics.REVERSE_POINTER_MOVES}"] = moved

    @property
    def stage(self) -> int:
        """RFCL's stage: 1 while reverse starts run (always 1 under ``mixed``), 2 once a
        ``staged`` schedule has switched to forward starts."""
        return 2 if self.staged and self.reverse is not None and self.reverse.stage_done else 1

    def progress(self) -> dict[str, Any]:
        """Reverse and forward progress (numbers only; t_i as min / mean / max)."""
        if self.reverse is None or self.forward is None:
            return {}
        rev = self.reverse.progress()
        pointers = rev.pop(metrics.REVERSE_START_POINTERS)
        rev[metrics.REVERSE_STAGE_DONE] = float(rev[metrics.REVERSE_STAGE_DONE])
        return {
            **rev,
            metrics.REVERSE_MIN_START_POINTER: float(min(pointers)),
            metrics.REVERSE_MEAN_START_POINTER: float(sum(pointers) / len(pointers)),
            metrics.REVERSE_MAX_START_POINTER: float(max(pointers)),
            **self.forward.progress(),
            metrics.CURRICULUM_EPISODES_RECORDED: float(self.episodes_recorded),
            metrics.CURRICULUM_STAGE: float(self.stage),
        }

    def state_dict(self) -> dict[str, Any]:
        """The master curricula for a checkpoint: reverse pointers t_i, streaks, solved flags,
        PLR windows, both rngs and the episode count (plain JSON-able values)."""
        return {**self._state(), _EPISODES_RECORDED: self.episodes_recorded}

    def load_state_dict(self, state: Mapping[str, Any], env_runner_group: Any) -> None:
        """Continue from a :meth:`state_dict` and push it to every EnvRunner, so the episodes
        sampled next start from the restored frontier.

        Raises:
            ValueError: The callback has no curricula (a run without one), or the state is of
                other demos (lengths) or forward seeds than this run's curricula.
        """
        if self.reverse is None or self.forward is None:
            raise ValueError("this run has no curriculum to restore a curriculum state into")
        self.reverse.load_state_dict(dict(state[REVERSE]))
        self.forward.load_state_dict(dict(state[FORWARD]))
        self.episodes_recorded = int(state.get(_EPISODES_RECORDED, 0))
        self._broadcast(env_runner_group)

    def _state(self) -> dict[str, Any]:
        assert self.reverse is not None
        assert self.forward is not None
        return {REVERSE: self.reverse.state_dict(), FORWARD: self.forward.state_dict()}

    def _broadcast(self, group: Any) -> None:
        state = self._state()
        group.foreach_env_runner(lambda er: _load_state(er, state), local_env_runner=True)

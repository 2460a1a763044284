"""MLflow records of a Tune job: one parent run, one nested child run per trial.

Everything is written from the driver by :class:`TrialRunRecorder`, a Tune ``Callback``: a single
writer, so the embedded sqlite store is safe with concurrent trials, and trials need no MLflow
access of their own (a cluster's workers may not reach the tracking server). Ray's own
``MLflowLoggerCallback`` is not used because it opens a new run whenever a trial starts, which
duplicates runs after ``Tuner.restore`` or a retry, and it has no parent run. Here a child run is
found again by its ``bidirpen.trial_id`` tag under the parent, so a restored or retried trial keeps
its one run; the parent is found again by the Tune experiment path.

Tags: git commit, config hash, seed, variant, algorithm, env, Ray / RLlib / Optuna / MLflow
versions, job kind (``tune`` | ``ablation``) and name.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import mlflow
from mlflow.entities import Metric, Param, RunStatus, RunTag
from mlflow.tracking import MlflowClient
from mlflow.utils.mlflow_tags import MLFLOW_PARENT_RUN_ID, MLFLOW_RUN_NAME
from ray import tune

from bidirpen_ray import metrics
from bidirpen_ray.config.loader import config_to_yaml
from bidirpen_ray.config.schema import ExperimentConfig
from bidirpen_ray.tracking.mlflow_run import MAX_PARAM_LENGTH, flatten, git_commit

TAG_JOB = "bidirpen.job"
TAG_NAME = "bidirpen.name"
TAG_EXPERIMENT_PATH = "bidirpen.tune_experiment_path"
TAG_TRIAL_ID = "bidirpen.trial_id"
TAG_CONFIG_HASH = "bidirpen.config_hash"
_BATCH = 900  # MLflow's log_batch takes at most 1000 metrics per call
#: How long the end of a job waits for an unreachable MLflow server to come back, writing what
#: the trials reported meanwhile (:meth:`TrialRunRecorder.on_experiment_end`).
FLUSH_WINDOW_S = 300.0
#: MLflow's REST client retries a refused request 7 times with exponential backoff (minutes);
#: the recorder keeps the records itself and tries again on the next event, so one try is enough.
os.environ.setdefault("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "1")
os.environ.setdefault("MLFLOW_HTTP_REQUEST_TIMEOUT", "20")

logger = logging.getLogger(__name__)


class TrackingOutageError(RuntimeError):
    """The MLflow server stayed unreachable past the job's end (message says what is unwritten)."""


@dataclass(frozen=True)
class _TrialRef:
    """What a record needs of a Tune trial (kept while the server is away)."""

    trial_id: str
    config: dict[str, Any]
    name: str

    @classmethod
    def of(cls, trial: Any) -> _TrialRef:
        return cls(str(trial.trial_id), dict(trial.config), str(trial))


@dataclass
class _Record:
    kind: str  # start | result | complete | error
    trial: _TrialRef
    result: dict[str, Any] = field(default_factory=dict)


def version_tags() -> dict[str, str]:
    import optuna
    import ray

    return {
        "git_commit": git_commit(),
        "ray_version": ray.__version__,
        "rllib_version": ray.__version__,
        "optuna_version": optuna.__version__,
        "mlflow_version": mlflow.__version__,
    }


def config_hash(exp: ExperimentConfig) -> str:
    """A short stable hash of the resolved config (same config, same hash)."""
    text = json.dumps(exp.model_dump(mode="json"), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _experiment_id(client: MlflowClient, name: str) -> str:
    found = client.get_experiment_by_name(name)
    if found is not None:
        return str(found.experiment_id)
    return str(client.create_experiment(name))


def parent_run(
    exp: ExperimentConfig, *, job: str, name: str, experiment_path: str, resume: bool
) -> str:
    """The parent run's id: found again by ``experiment_path`` on resume, else created."""
    client = MlflowClient(tracking_uri=exp.tracking.tracking_uri)
    experiment_id = _experiment_id(client, exp.tracking.experiment_name)
    if resume:
        runs = client.search_runs(
            [experiment_id],
            filter_string=f"tags.`{TAG_EXPERIMENT_PATH}` = '{experiment_path}'",
            max_results=1,
        )
        if runs:
            client.update_run(runs[0].info.run_id, status="RUNNING")
            return str(runs[0].info.run_id)
    tags = {
        **version_tags(),
        TAG_JOB: job,
        TAG_NAME: name,
        TAG_EXPERIMENT_PATH: experiment_path,
        TAG_CONFIG_HASH: config_hash(exp),
        "env": exp.env.name,
        MLFLOW_RUN_NAME: f"{job}:{name}",
    }
    run = client.create_run(experiment_id, tags=tags, run_name=f"{job}:{name}")
    run_id = str(run.info.run_id)
    client.log_text(run_id, config_to_yaml(exp), "config.yaml")
    return run_id


def finish_parent(tracking_uri: str, run_id: str, status: str) -> None:
    """End the parent run: ``FINISHED``, ``FAILED``, or ``KILLED`` (stopped, resumable)."""
    MlflowClient(tracking_uri=tracking_uri).set_terminated(run_id, status=status)


def log_text(tracking_uri: str, run_id: str, text: str, artifact_file: str) -> None:
    """Store ``text`` as the artifact ``artifact_file`` of the run (e.g. the best trial's YAML)."""
    MlflowClient(tracking_uri=tracking_uri).log_text(run_id, text, artifact_file)


def _finite(values: Mapping[str, Any]) -> dict[str, float]:
    out = {}
    for key, value in values.items():
        if isinstance(value, bool) or not isinstance(value, int | float):
            continue
        if math.isfinite(float(value)):
            out[key] = float(value)
    return out


class TrialRunRecorder(tune.Callback):
    """Driver-side Tune callback writing each trial to its own nested MLflow run.

    An unreachable server loses nothing: every event becomes a record, written in order; one
    that fails stays queued with the ones after it and is tried again on the next event and, at
    the job's end, for up to :data:`FLUSH_WINDOW_S` (then :class:`TrackingOutageError`). Metric
    points carry their own step and timestamp, so late ones land where they belong.

    Args:
        tracking_uri: The MLflow store.
        experiment_name: The MLflow experiment of the parent and child runs.
        parent_run_id: The job's parent run (:func:`parent_run`).
        job: ``tune`` or ``ablation`` (a tag).
        experiment_of: A trial's config -> its experiment (tags and params of its run); a
            module-level function, since the callback is pickled with the Tuner's state.
    """

    def __init__(
        self,
        tracking_uri: str,
        experiment_name: str,
        parent_run_id: str,
        job: str,
        experiment_of: Callable[[Mapping[str, Any]], ExperimentConfig],
    ):
        self.tracking_uri = tracking_uri
        self.experiment_name = experiment_name
        self.parent_run_id = parent_run_id
        self.job = job
        self.experiment_of = experiment_of
        self._client: MlflowClient | None = None
        self._runs: dict[str, str] = {}
        self._nodes: dict[str, dict[str, str]] = {}
        #: Records not written yet, oldest first: the server was unreachable (buffer, retry).
        self._pending: list[_Record] = []
        self._outage_since: float | None = None

    @property
    def client(self) -> MlflowClient:
        if self._client is None:
            self._client = MlflowClient(tracking_uri=self.tracking_uri)
        return self._client

    def _child_run(self, trial: _TrialRef) -> str:
        if trial.trial_id in self._runs:
            return self._runs[trial.trial_id]
        experiment_id = _experiment_id(self.client, self.experiment_name)
        existing = self.client.search_runs(
            [experiment_id],
            filter_string=(
                f"tags.`{TAG_TRIAL_ID}` = '{trial.trial_id}' and "
                f"tags.`{MLFLOW_PARENT_RUN_ID}` = '{self.parent_run_id}'"
            ),
            max_results=1,
        )
        if existing:
            run_id = str(existing[0].info.run_id)
            self.client.update_run(run_id, status="RUNNING")
        else:
            run_id = self._create_child(trial, experiment_id)
        self._runs[trial.trial_id] = run_id
        return run_id

    def _create_child(self, trial: _TrialRef, experiment_id: str) -> str:
        exp = self.experiment_of(trial.config)
        tags = {
            **version_tags(),
            MLFLOW_PARENT_RUN_ID: self.parent_run_id,
            TAG_TRIAL_ID: trial.trial_id,
            TAG_JOB: self.job,
            TAG_CONFIG_HASH: config_hash(exp),
            "algorithm": exp.algorithm.name,
            "variant": exp.variant,
            "env": exp.env.name,
            "seed": str(exp.seed),
            "trial_name": trial.name,
        }
        # The checkpoint an `ablate --continue-from` trial starts from; the key is
        # tune/continuation.py's grid_point_key, written out here (tracking sits below tune).
        sources = trial.config.get("continue_from") or {}
        source = sources.get(json.dumps(dict(trial.config.get("params") or {}), sort_keys=True))
        if source:
            tags["continued_from"] = str(source)
        run = self.client.create_run(experiment_id, tags=tags, run_name=trial.name)
        run_id = str(run.info.run_id)
        params = [
            Param(key, str(value)[:MAX_PARAM_LENGTH])
            for key, value in flatten(exp.model_dump(mode="json")).items()
        ]
        sampled = [
            Param(f"sampled.{key}", str(value)[:MAX_PARAM_LENGTH])
            for key, value in (trial.config.get("params") or {}).items()
        ]
        for start in range(0, len(params) + len(sampled), 90):
            self.client.log_batch(run_id, params=(params + sampled)[start : start + 90])
        self.client.log_text(run_id, config_to_yaml(exp), "config.yaml")
        return run_id

    # -- Tune's hooks: each event becomes a record, then every pending record is written -------
    def on_trial_start(self, iteration: int, trials: list[Any], trial: Any, **info: Any) -> None:
        self._record(_Record("start", _TrialRef.of(trial)))

    def on_trial_restore(self, iteration: int, trials: list[Any], trial: Any, **info: Any) -> None:
        self._record(_Record("start", _TrialRef.of(trial)))

    def on_trial_result(
        self, iteration: int, trials: list[Any], trial: Any, result: dict[str, Any], **info: Any
    ) -> None:
        self._record(_Record("result", _TrialRef.of(trial), dict(result)))

    def on_trial_complete(self, iteration: int, trials: list[Any], trial: Any, **info: Any) -> None:
        self._record(_Record("complete", _TrialRef.of(trial)))

    def on_trial_error(self, iteration: int, trials: list[Any], trial: Any, **info: Any) -> None:
        self._record(_Record("error", _TrialRef.of(trial)))

    def on_experiment_end(self, trials: list[Any], **info: Any) -> None:
        deadline = time.monotonic() + FLUSH_WINDOW_S
        while self._pending and time.monotonic() < deadline:
            time.sleep(2.0)
            self._flush()
        if self._pending:
            trials_left = sorted({r.trial.name for r in self._pending})
            raise TrackingOutageError(
                f"MLflow server {self.tracking_uri} unreachable for {FLUSH_WINDOW_S:.0f} s after "
                f"the job ended: {len(self._pending)} records of {len(trials_left)} trials "
                f"({', '.join(trials_left[:5])}) are not in MLflow; the trials' results are in "
                "Tune's storage (result.json of each trial)"
            )

    @property
    def pending(self) -> int:
        """Records not written to MLflow yet."""
        return len(self._pending)

    def _record(self, record: _Record) -> None:
        self._pending.append(record)
        self._flush()

    def _flush(self) -> None:
        while self._pending:
            try:
                self._write(self._pending[0])
            except Exception as err:  # MlflowException, requests' errors, timeouts
                if self._outage_since is None:
                    self._outage_since = time.monotonic()
                    logger.warning(
                        "MLflow server %s unreachable (%s); keeping the records and retrying",
                        self.tracking_uri,
                        type(err).__name__,
                    )
                return
            self._pending.pop(0)
            if self._outage_since is not None:
                logger.warning(
                    "MLflow server %s back after %.0f s; writing the kept records",
                    self.tracking_uri,
                    time.monotonic() - self._outage_since,
                )
                self._outage_since = None

    def _write(self, record: _Record) -> None:
        run_id = self._child_run(record.trial)
        if record.kind == "result":
            self._write_result(run_id, record.trial, record.result)
        elif record.kind == "complete":
            self.client.set_tag(run_id, "trial_status", "completed")
            self.client.set_terminated(run_id, status=RunStatus.to_string(RunStatus.FINISHED))
        elif record.kind == "error":
            self.client.log_batch(run_id, tags=[RunTag("trial_status", "error")])
            self.client.set_terminated(run_id, status=RunStatus.to_string(RunStatus.FAILED))

    def _write_result(self, run_id: str, trial: _TrialRef, result: dict[str, Any]) -> None:
        if result.get(metrics.REPLAYED_FINAL_RESULT):
            return  # the same final result was logged before the driver died
        # Where the trial and its remote actors run (they move after a node failure).
        placement = {key: str(result[key]) for key in metrics.PLACEMENT_KEYS if key in result}
        if result.get(metrics.NODE_ID) and self._nodes.get(trial.trial_id) != placement:
            for key, value in placement.items():
                self.client.set_tag(run_id, key, value)
            self._nodes[trial.trial_id] = placement
        # Env steps, or iterations for a trial that samples none (plain DP): never all at 0.
        step = int(
            result.get(
                metrics.PROGRESS_STEP,
                result.get(metrics.ENV_STEPS, result.get(metrics.TUNE_TRAINING_ITERATION, 0)),
            )
        )
        timestamp = int(1000 * float(result.get(metrics.TUNE_TIMESTAMP, 0)))
        values = _finite(
            {
                k: v
                for k, v in result.items()
                if "/" in k or k in (metrics.SCORE, metrics.PENALTY_COST)
            }
        )
        batch = [Metric(k, v, timestamp, step) for k, v in values.items()]
        for start in range(0, len(batch), _BATCH):
            self.client.log_batch(run_id, metrics=batch[start : start + _BATCH])

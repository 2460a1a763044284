"""Episode-outcome metrics logged from every EnvRunner (success, direction, penalty components).

The env reports ``success`` and ``is_reverse`` in its infos (§III.C: episodes carry their
direction); :class:`~bidirpen_ray.envs.penalty_wrapper.PenaltyRewardWrapper` adds the raw reward and
the per-step penalty components. Summing them here gives the raw vs. adjusted return of §IV.
"""

from __future__ import annotations

from typing import Any

from ray.rllib.callbacks.callbacks import RLlibCallback

from bidirpen_ray import metrics

#: Episodes averaged for the smoothed training metrics.
METRICS_WINDOW = 100


class EpisodeOutcomeCallback(RLlibCallback):
    """Log success rate (overall and per direction), raw/adjusted return and penalty sums."""

    def on_episode_end(self, *, episode: Any, metrics_logger: Any = None, **kwargs: Any) -> None:
        if metrics_logger is None:
            return
        infos = episode.get_infos()
        if not infos:
            return
        first, last = infos[0], infos[-1]
        success = float(bool(last.get("success", False)))
        is_reverse = bool(first.get("is_reverse", False))
        log = metrics_logger.log_value
        log(metrics.SUCCESS_RATE, success, reduce="mean", window=METRICS_WINDOW)
        log(
            metrics.REVERSE_EPISODE_FRACTION,
            float(is_reverse),
            reduce="mean",
            window=METRICS_WINDOW,
        )
        direction_key = metrics.SUCCESS_RATE_REVERSE if is_reverse else metrics.SUCCESS_RATE_FORWARD
        log(direction_key, success, reduce="mean", window=METRICS_WINDOW)

        step_infos = infos[1:]  # infos[0] is the reset info
        adjusted_return = float(episode.get_return())
        if step_infos and "raw_reward" in step_infos[0]:
            raw_return = sum(float(info["raw_reward"]) for info in step_infos)
            dev = sum(float(info.get("penalty_dev", 0.0)) for info in step_infos)
            unused = sum(float(info.get("penalty_unused", 0.0)) for info in step_infos)
            total = sum(float(info.get("penalty", 0.0)) for info in step_infos)
            dev_key = metrics.PENALTY_DEV_REVERSE if is_reverse else metrics.PENALTY_DEV_FORWARD
            log(dev_key, dev, reduce="mean", window=METRICS_WINDOW)
            log(metrics.PENALTY_UNUSED, unused, reduce="mean", window=METRICS_WINDOW)
            log(metrics.PENALTY_TOTAL, total, reduce="mean", window=METRICS_WINDOW)
            log(metrics.ADJUSTED_RETURN_MEAN, adjusted_return, reduce="mean", window=METRICS_WINDOW)
        else:
            # Unshaped env (no penalty, or on-policy: the learner shapes and logs the adjusted
            # return itself under learners/).
            raw_return = adjusted_return
        log(metrics.RAW_RETURN_MEAN, raw_return, reduce="mean", window=METRICS_WINDOW)

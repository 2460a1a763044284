"""Episode-outcome metrics logged from every EnvRunner (success, direction, penalty components).

The env reports ``success`` and ``is_reverse`` in its infos (§III.C: episodes carry their
direction); :class:`~bidirpen_ray.envs.penalty_wrapper.PenaltyRewardWrapper` adds the raw reward and
the per-step penalty components. Summing them here gives the raw vs. adjusted return of §IV.
"""

from __future__ import annotations

from typing import Any

from ray.rllib.callbacks.callbacks import RLlibCallback

from bidirpen_ray import info_keys, metrics

#: Episodes averaged for the smoothed training metrics.
METRICS_WINDOW = 100


class EpisodeOutcomeCallback(RLlibCallback):
    """Log success rate (overall and per direction), raw/adjusted return and penalty sums."""

    def on_episode_end(
        self,
        *,
        episode: Any,
        prev_episode_chunks: list[Any] | None = None,
        metrics_logger: Any = None,
        **kwargs: Any,
    ) -> None:
        if metrics_logger is None:
            return
        # Off-policy EnvRunners sample in short fragments: the episode arrives as chunks, and
        # `episode` is only the last one. Sums run over all of them.
        chunks = [*(prev_episode_chunks or []), episode]
        first_infos = chunks[0].get_infos()
        last_infos = episode.get_infos()
        if not first_infos or not last_infos:
            return
        success = float(bool(last_infos[-1].get(info_keys.SUCCESS, False)))
        is_reverse = bool(first_infos[0].get(info_keys.IS_REVERSE, False))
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

        # Each chunk's infos[0] belongs to the state it started from (the previous chunk's end).
        step_infos = [info for chunk in chunks for info in chunk.get_infos()[1:]]
        adjusted_return = float(sum(chunk.get_return() for chunk in chunks))
        if step_infos and info_keys.RAW_REWARD in step_infos[0]:
            raw_return = sum(float(info[info_keys.RAW_REWARD]) for info in step_infos)
            dev = sum(float(info.get(info_keys.PENALTY_DEV, 0.0)) for info in step_infos)
            unused = sum(float(info.get(info_keys.PENALTY_UNUSED, 0.0)) for info in step_infos)
            total = sum(float(info.get(info_keys.STEP_PENALTY, 0.0)) for info in step_infos)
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

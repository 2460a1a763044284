"""Our RLlib learners for the update benchmarks, built without an env, and their replay data.

Learners (``--learner``), on Box(obs) → Box(act) with one local learner: ``stock_sac`` (RLlib's
own ``SACConfig``, fcnet [256]×3 ReLU), ``bidir_sac`` and ``bidir_rlpd`` (ours, built by the
project's config path, PickCube-v1 with the penalty and the curriculum on). The replayed data are
random, with the infos the penalty pieces read (direction, p_t, a*_t), so the §VI.E policy term
is on.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from .nets import Sizes, module_nets
from .plain import PlainSAC, PlainSpec
from .timing import Case, Feed

LEARNERS = ("stock_sac", "bidir_sac", "bidir_rlpd")


def stock_semantics(spec: PlainSpec) -> PlainSpec:
    """RLlib's continuous SAC loss: twin-Q min target with entropy backup, Huber critic loss,
    actor on min(Q1, Q2), actor and α every step."""
    return dataclasses.replace(
        spec,
        subset=spec.ensemble,
        backup_entropy=True,
        critic_loss="huber",
        actor_q="min",
        actor_update_freq=1,
    )


@dataclasses.dataclass
class RLlibLearner:
    """A built learner group with its local learner and the plain update's settings that
    mirror its loss. All cases share the learner, so :meth:`timesteps` counts its updates
    itself: the env-step count it reports must grow, or DQN's target sync (``timestep −
    last_update ≥ target_network_update_freq``) would skip the Polyak step."""

    name: str
    group: Any
    learner: Any
    plain: PlainSpec
    columns_kwargs: dict[str, Any] | None = None
    updates: int = 0

    def timesteps(self) -> dict[str, Any]:
        """``timesteps`` of the next ``update`` call (one more env step than the last)."""
        from ray.rllib.utils.metrics import NUM_ENV_STEPS_SAMPLED_LIFETIME

        self.updates += 1
        return {NUM_ENV_STEPS_SAMPLED_LIFETIME: 1000 + self.updates}


def box_spaces(sizes: Sizes) -> tuple[Any, Any]:
    import gymnasium as gym

    return (
        gym.spaces.Box(-np.inf, np.inf, (sizes.obs,), np.float32),
        gym.spaces.Box(-1.0, 1.0, (sizes.act,), np.float32),
    )


def project_config(algo: str, sizes: Sizes, overrides: Sequence[str]) -> Any:
    """Our algorithm config through the project's config path (``load_config`` → builder)."""
    from bidirpen_ray.algorithms.registry import algorithm_builder
    from bidirpen_ray.config import load_config

    exp = load_config(
        None,
        [
            f"algorithm.name={algo}",
            "env.name=PickCube-v1",
            f"algorithm.hidden_sizes=[{','.join(map(str, sizes.hidden))}]",
            f"algorithm.sac.train_batch_size={sizes.batch}",
            "penalty.enabled=true",
            "curriculum.bidirectional=true",
            "tracking.enabled=false",
            *overrides,
        ],
    )
    return algorithm_builder(algo)(exp)


def build_learner(name: str, sizes: Sizes, args: argparse.Namespace, ensemble: int) -> RLlibLearner:
    """The learner named ``name`` on a Box(obs) → Box(act) task, one local learner
    (``ensemble``: BidirRLPD's E; the SAC learners have their twin Q).

    Raises:
        ValueError: unknown ``name``, or the learner cannot be built for Box actions (its error).
    """
    obs_space, act_space = box_spaces(sizes)
    twin = stock_semantics(PlainSpec(ensemble=2, layer_norm=False, batched=False, gamma=0.99))
    if name == "stock_sac":
        from ray.rllib.algorithms.sac import SACConfig

        config = SACConfig().rl_module(
            model_config={
                "fcnet_hiddens": list(sizes.hidden),
                "fcnet_activation": "relu",
                "head_fcnet_hiddens": [],
            }
        )
        config.training(train_batch_size_per_learner=sizes.batch, tau=0.005)
        plain = twin
    elif name == "bidir_sac":
        config = project_config("sac", sizes, args.set)
        plain = twin
    elif name == "bidir_rlpd":
        overrides = [f"algorithm.rlpd.critic_ensemble_size={ensemble}"]
        if args.rlpd_actor_freq is not None:
            overrides.append(f"algorithm.rlpd.actor_update_every={args.rlpd_actor_freq}")
        config = project_config("rlpd", sizes, [*overrides, *args.set])
        plain = PlainSpec.of_rlpd(config)
    else:
        raise ValueError(f"--learner must be one of {LEARNERS}, got {name!r}")
    config.environment(observation_space=obs_space, action_space=act_space).learners(num_learners=0)
    if args.no_nan_check:
        # RLlib 2.60's TorchLearner.apply_gradients runs no isfinite check at all with this on.
        config.framework(torch_skip_nan_gradients=True)
    group = config.build_learner_group()
    learner = group._learner
    columns_kwargs = None
    if name == "bidir_rlpd":
        from bidirpen_ray.algorithms.bidir_rlpd.bidir_rlpd import policy_term_columns

        columns_kwargs = policy_term_columns(act_space, learner.penalty, config.sac.policy_penalty)
    return RLlibLearner(name, group, learner, plain, columns_kwargs)


def plain_for(rl: RLlibLearner, sizes: Sizes) -> PlainSAC:
    """The plain update on a copy of the learner's own networks (identical sizes)."""
    actor, critics = module_nets(rl.learner)
    return PlainSAC.build(sizes, rl.plain, actor=actor, critics=critics)


def param_counts(rl: RLlibLearner) -> dict[str, int]:
    """Trained parameters per top-level child of the learner's module (targets excluded)."""
    from ray.rllib.core import DEFAULT_MODULE_ID

    module = rl.learner.module[DEFAULT_MODULE_ID]
    return {
        n: sum(p.numel() for p in m.parameters())
        for n, m in module.named_children()
        if not n.startswith("target")
    }


class ReplaySource:
    """Random replay data in the two forms our learners are fed, from one random episode whose
    infos carry what the penalty pieces read (direction, p_t, a*_t):

    * ``episodes()``: one-transition episodes from RLlib's uniform ``EpisodeReplayBuffer``, as
      SAC's ``training_step`` hands them to ``LearnerGroup.update(episodes=...)``;
    * ``columns(n)``: ``n`` rows of the episode's transition columns
      (:func:`~bidirpen_ray.algorithms.bidir_rlpd.transition_table.transition_columns`) as a
      numpy ``MultiAgentBatch``, as BidirRLPD's ``training_step`` hands them to
      ``LearnerGroup.update(batch=...)``.
    """

    def __init__(
        self, sizes: Sizes, gamma: float, columns_kwargs: dict[str, Any] | None, seed: int = 0
    ) -> None:
        from ray.rllib.env.single_agent_episode import SingleAgentEpisode
        from ray.rllib.utils.replay_buffers.episode_replay_buffer import EpisodeReplayBuffer

        from bidirpen_ray import info_keys

        obs_space, act_space = box_spaces(sizes)
        rng = np.random.default_rng(seed)
        T = 4 * sizes.batch
        infos = [
            {
                info_keys.IS_REVERSE: bool(rng.random() < 0.5),
                info_keys.STEP_PENALTY: float(rng.random()),
                info_keys.REFERENCE_ACTION: rng.uniform(-1, 1, sizes.act).astype(np.float32),
            }
            for _ in range(T + 1)
        ]
        self.episode = SingleAgentEpisode(
            observations=list(rng.standard_normal((T + 1, sizes.obs)).astype(np.float32)),
            actions=list(rng.uniform(-1, 1, (T, sizes.act)).astype(np.float32)),
            rewards=list(rng.standard_normal(T).astype(np.float32)),
            infos=infos,
            terminated=False,
            len_lookback_buffer=0,
            observation_space=obs_space,
            action_space=act_space,
        )
        self.buffer = EpisodeReplayBuffer(capacity=10 * T)
        self.buffer.add([copy.deepcopy(self.episode)])
        self.table: dict[str, np.ndarray] | None = None
        if columns_kwargs is not None:
            from bidirpen_ray.algorithms.bidir_rlpd.transition_table import transition_columns

            self.table = transition_columns([self.episode], **columns_kwargs)
        self.sizes, self.gamma, self.rng = sizes, gamma, rng

    def episodes(self) -> list[Any]:
        return self.buffer.sample(
            num_items=self.sizes.batch,
            n_step=1,
            gamma=self.gamma,
            sample_episodes=True,
            batch_length_T=0,
            lookback=0,
        )

    def columns(self, rows: int) -> Any:
        from ray.rllib.core import DEFAULT_MODULE_ID
        from ray.rllib.policy.sample_batch import MultiAgentBatch, SampleBatch

        if self.table is None:
            raise ValueError("this learner is fed episodes, not transition columns")
        index = self.rng.integers(0, len(self.table["rewards"]), rows)
        data = {k: v[index] for k, v in self.table.items()}
        return MultiAgentBatch({DEFAULT_MODULE_ID: SampleBatch(data)}, env_steps=rows)


def one_batch(rl: RLlibLearner, source: ReplaySource) -> tuple[Any, Any]:
    """One B-row train batch as the learner's ``update`` sees it, as a torch and a numpy
    ``MultiAgentBatch``: the learner connector's output for episode-fed learners, the transition
    columns for column-fed ones."""
    from ray.rllib.policy.sample_batch import MultiAgentBatch, SampleBatch

    learner = rl.learner
    if rl.columns_kwargs is not None:
        as_numpy = source.columns(source.sizes.batch)
        data = {
            m: {k: torch.from_numpy(np.asarray(v)) for k, v in b.items()}
            for m, b in as_numpy.policy_batches.items()
        }
        as_torch = MultiAgentBatch(
            {m: SampleBatch(d) for m, d in data.items()}, env_steps=source.sizes.batch
        )
        return as_torch, as_numpy
    data = learner._learner_connector(
        rl_module=learner.module,
        batch={},
        episodes=source.episodes(),
        shared_data={},
        metrics=learner.metrics,
    )
    n = source.sizes.batch
    as_torch = MultiAgentBatch({m: SampleBatch(d) for m, d in data.items()}, env_steps=n)
    as_numpy = MultiAgentBatch(
        {m: SampleBatch({k: v.numpy() for k, v in d.items()}) for m, d in data.items()},
        env_steps=n,
    )
    return as_torch, as_numpy


def training_call(rl: RLlibLearner, source: ReplaySource, steps: int) -> Case:
    """The call our training loop makes: ``LearnerGroup.update(episodes=...)`` (SAC family) or
    ``LearnerGroup.update(batch=<steps·B columns>, minibatch_size=B)`` (BidirRLPD), ``steps``
    gradient steps per call for the latter."""
    group, size = rl.group, source.sizes.batch
    if rl.columns_kwargs is None:
        feed = Feed(source.episodes)
        return Case(
            "group.update(episodes)",
            lambda _: group.update(episodes=feed.pop(), timesteps=rl.timesteps()),
            feed.prepare,
        )
    feed = Feed(lambda: source.columns(steps * size))
    return Case(
        f"group.update({steps}xB cols)",
        lambda _: group.update(
            batch=feed.pop(),
            timesteps=rl.timesteps(),
            minibatch_size=size,
            num_epochs=1,
            shuffle_batch_per_epoch=False,
        ),
        feed.prepare,
        steps_per_call=steps,
    )

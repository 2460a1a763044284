"""The algorithm catalogue: what each algorithm is, as data, in one place.

One :class:`AlgorithmEntry` per algorithm name: the settings sections it reads, where its
penalty is computed, whether its RL module carries a state between env steps, how it uses the
demonstrations, which task families it supports (and what to use instead elsewhere), and the
few settings rules that belong to the algorithm itself. Config validation, the bridge to RLlib,
the sampling path, demo preparation and the run loop read these traits; nothing else in the
package branches on an algorithm's name string. The builder of each algorithm's RLlib config is
:mod:`bidirpen_ray.algorithms.registry`'s, which maps a name to its builder only
(docs/architecture.md; the paper's algorithms: §VI).

This module imports nothing of RLlib or torch: the schema validates against it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

#: Where an algorithm's penalty p_t is computed (docs/method.md, "Where the penalty is computed"):
#: ``env`` -- the EnvRunners' env wrapper, stored with each transition (replayed samples must
#: carry it; Diffusion Policy's weights and TD-MPC2's replay read it there); ``learner`` -- the
#: learner connector, from whole episodes (on-policy PPO); ``none`` -- RLlib's stock reference
#: rows take no penalty.
PenaltySite = Literal["env", "learner", "none"]

#: How an algorithm reads the experiment's one demo dataset, beyond the reverse curriculum's
#: starts and the penalty's references (which every algorithm with those switches on shares):
#: ``kl_target`` -- π_target by behaviour cloning for β·KL when β > 0 (§III.B, §VI.A);
#: ``offline_batches`` -- RLPD's demo half of each batch when ``rlpd.demo_fraction > 0``;
#: ``imitation`` -- Diffusion Policy's training set, always; ``replay_seed`` -- TD-MPC2's replay
#: seeded with the demos when ``tdmpc2.seed_demos`` is on; ``none`` -- no other use.
DemoUse = Literal["none", "kl_target", "offline_batches", "imitation", "replay_seed"]

#: The setting that switches each optional demo use off (what a refusal suggests).
DEMO_USE_SWITCH: dict[DemoUse, str] = {
    "kl_target": "penalty.beta: 0",
    "offline_batches": "algorithm.rlpd.demo_fraction: 0",
    "replay_seed": "algorithm.tdmpc2.seed_demos: false",
}

#: The task families of :mod:`bidirpen_ray.envs.registry`.
GRID_MAZE = "grid_maze"
MANISKILL = "maniskill"


@dataclass(frozen=True)
class AlgorithmEntry:
    """One algorithm's traits.

    Attributes:
        name: The ``algorithm.name`` that selects it.
        summary: One line for ``--help`` and the docs.
        sections: The ``algorithm.<section>`` settings models it reads (besides the shared
            fields of ``algorithm``), each handed whole to its RLlib config, module and learner.
        penalty_site: Where its penalty is computed (:data:`PenaltySite`).
        stateful: Its RL module carries a state from step to step on the EnvRunner
            (``STATE_IN`` / ``STATE_OUT``): it samples through RLlib's default connector
            pipelines, which move that state; the others take the lean path.
        stock: RLlib's own algorithm, kept as a reference row: no penalty, no curriculum.
        demo_use: How it reads the demos (:data:`DemoUse`).
        demos_as_sparse_episodes: Its demos become episodes of the training env with the
            task's sparse reward, so a ManiSkill run that reads them needs ``reward_mode:
            sparse``.
        families: The task families it trains on.
        elsewhere: What to use instead on a task family it does not support (the refusal's
            second half).
        default_beta: β of the KL term when ``penalty.beta`` is unset.
        requires_beta: It is the β·KL objective itself, so β = 0 is an error.
        one_step_replay: It replays one-step transitions (``algorithm.sac.n_step`` must be 1).
        samples_env_steps_setting: A boolean setting ``section.field`` that, when false, makes a
            run sample no env steps (plain Diffusion Policy on its demos); None: it always
            samples.
    """

    name: str
    summary: str
    sections: tuple[str, ...]
    penalty_site: PenaltySite
    stateful: bool
    stock: bool
    demo_use: DemoUse
    demos_as_sparse_episodes: bool
    families: frozenset[str]
    elsewhere: str
    default_beta: float
    requires_beta: bool
    one_step_replay: bool
    samples_env_steps_setting: str | None

    @property
    def takes_penalty_in_env(self) -> bool:
        """Whether its EnvRunners' env computes p_t per step (``penalty`` in each step's info)."""
        return self.penalty_site == "env"

    def supports(self, family: str) -> bool:
        """Whether it trains on tasks of ``family``."""
        return family in self.families

    def refusal(self, env_name: str, family: str) -> str:
        """The config error for a task of an unsupported ``family``, saying what would work."""
        kind = "discrete" if family == GRID_MAZE else "continuous"
        return (
            f"algorithm {self.name!r} ({self.summary}); {env_name!r} has {kind} actions: "
            f"{self.elsewhere}"
        )


_BOTH = frozenset({GRID_MAZE, MANISKILL})
_GRID_INSTEAD = (
    "use a ManiSkill task (e.g. PushCube-v1, PickCube-v1), or ppo, sac or rlpd on the grid maze"
)

#: Every algorithm ``bidirpen train`` can build, in the order ``--help`` lists them.
CATALOGUE: dict[str, AlgorithmEntry] = {
    entry.name: entry
    for entry in (
        AlgorithmEntry(
            name="ppo",
            summary="PPO with the dual value heads V_F / V_R (§III.C)",
            sections=(),
            penalty_site="learner",
            stateful=False,
            stock=False,
            demo_use="kl_target",
            demos_as_sparse_episodes=False,
            families=_BOTH,
            elsewhere="",
            default_beta=0.0,
            requires_beta=False,
            one_step_replay=False,
            samples_env_steps_setting=None,
        ),
        AlgorithmEntry(
            name="sac",
            summary="SAC with the §VI.E policy penalty",
            sections=("sac",),
            penalty_site="env",
            stateful=False,
            stock=False,
            demo_use="none",
            demos_as_sparse_episodes=False,
            families=_BOTH,
            elsewhere="",
            default_beta=0.0,
            requires_beta=False,
            one_step_replay=False,
            samples_env_steps_setting=None,
        ),
        AlgorithmEntry(
            name="rlpd",
            summary="RLPD: SAC with a LayerNorm critic ensemble and 50/50 demo batches",
            sections=("sac", "rlpd"),
            penalty_site="env",
            stateful=False,
            stock=False,
            demo_use="offline_batches",
            demos_as_sparse_episodes=True,
            families=_BOTH,
            elsewhere="",
            default_beta=0.0,
            requires_beta=False,
            one_step_replay=True,
            samples_env_steps_setting=None,
        ),
        AlgorithmEntry(
            name="ppo_lagrangian",
            summary="PPO-Lagrangian, the constrained baseline (§VI.A)",
            sections=("lagrangian",),
            penalty_site="learner",
            stateful=False,
            stock=False,
            demo_use="kl_target",
            demos_as_sparse_episodes=False,
            families=_BOTH,
            elsewhere="",
            default_beta=0.0,
            requires_beta=False,
            one_step_replay=False,
            samples_env_steps_setting=None,
        ),
        AlgorithmEntry(
            name="ppo_kl",
            summary="PPO + β·KL to a behaviour-cloned π_target (§III.B)",
            sections=("kl_target",),
            penalty_site="learner",
            stateful=False,
            stock=False,
            demo_use="kl_target",
            demos_as_sparse_episodes=False,
            families=_BOTH,
            elsewhere="",
            default_beta=0.1,
            requires_beta=True,
            one_step_replay=False,
            samples_env_steps_setting=None,
        ),
        AlgorithmEntry(
            name="rllib_sac",
            summary="RLlib's stock SAC, the reference row",
            sections=("sac",),
            penalty_site="none",
            stateful=False,
            stock=True,
            demo_use="none",
            demos_as_sparse_episodes=False,
            families=_BOTH,
            elsewhere="",
            default_beta=0.0,
            requires_beta=False,
            one_step_replay=False,
            samples_env_steps_setting=None,
        ),
        AlgorithmEntry(
            name="dp",
            summary="Diffusion Policy: it denoises continuous action chunks (§VI.C)",
            sections=("dp",),
            penalty_site="env",
            stateful=True,
            stock=False,
            demo_use="imitation",
            demos_as_sparse_episodes=True,
            families=frozenset({MANISKILL}),
            elsewhere=_GRID_INSTEAD,
            default_beta=0.0,
            requires_beta=False,
            one_step_replay=False,
            samples_env_steps_setting="dp.self_imitation",
        ),
        AlgorithmEntry(
            name="tdmpc2",
            summary="TD-MPC2: it plans continuous actions with MPPI (§VI.D)",
            sections=("tdmpc2",),
            penalty_site="env",
            stateful=True,
            stock=False,
            demo_use="replay_seed",
            demos_as_sparse_episodes=False,
            families=frozenset({MANISKILL}),
            elsewhere=_GRID_INSTEAD,
            default_beta=0.0,
            requires_beta=False,
            one_step_replay=False,
            samples_env_steps_setting=None,
        ),
    )
}

#: The names ``algorithm.name`` accepts, in catalogue order.
ALGORITHM_NAMES: tuple[str, ...] = tuple(CATALOGUE)


def algorithm_entry(name: str) -> AlgorithmEntry:
    """The catalogue entry of ``name``; ``ValueError`` listing the known names otherwise."""
    try:
        return CATALOGUE[name]
    except KeyError:
        raise ValueError(
            f"unknown algorithm {name!r}; allowed: {', '.join(ALGORITHM_NAMES)}"
        ) from None


def stateful_names() -> list[str]:
    """The stateful algorithms' names, sorted (for help texts)."""
    return sorted(entry.name for entry in CATALOGUE.values() if entry.stateful)

"""Shared pieces of the SAC/RLPD update benchmarks (``scripts/bench_sac_*.py``).

* :mod:`sac_bench.nets`: problem sizes, the plain update's actor and critic ensembles (a loop of
  E modules, one stacked-weight network), and adapters over an RLlib module's own networks;
* :mod:`sac_bench.plain`: the plain-PyTorch SAC/RLPD update (:func:`~sac_bench.plain.sac_update`)
  and its self-check against RLlib's distribution;
* :mod:`sac_bench.timing`: the clock, alternating rounds and within-round ratios;
* :mod:`sac_bench.learners`: our RLlib learners built without an env, and their replay data;
* :mod:`sac_bench.breakdown`: one gradient step of a learner split into RLlib's phases;
* :mod:`sac_bench.cli`: the options every script shares, start-up and the JSON output.

The scripts put ``scripts/`` on ``sys.path`` by being run from it (``python scripts/...``).
"""

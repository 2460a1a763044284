"""Shared pieces of ``scripts/bench_learner_floor.py``: each learner against its GEMM floor.

* :mod:`floor_bench.gemm`: capture an update's GEMM-class ops with ``torch.profiler`` and replay
  them alone on random tensors of the recorded shapes (the floor), with their FLOPs;
* :mod:`floor_bench.timing`: alternating rounds in ms per update, within-round ratios;
* :mod:`floor_bench.common`: the shipped configs, the env's spaces, the RLlib learner group;
* :mod:`floor_bench.rlpd`, :mod:`floor_bench.tdmpc2`, :mod:`floor_bench.dp`: each learner's plain
  PyTorch update (b) and our learner's call (c), plus TD-MPC2's MPPI step and DP's DDIM loop.

The script puts ``scripts/`` on ``sys.path`` by being run from it (``python scripts/...``), as the
``sac_bench`` scripts do; ``bench_tdmpc2`` and ``bench_dp`` helpers are imported from there.
"""

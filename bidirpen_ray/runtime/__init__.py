"""Run wiring, above the envs, curricula, config, connectors and algorithms it joins.

``env_factory`` (the RLlib env creator: task, curriculum reset wrapper, penalty shaping) and
``bridge`` (the one ``ExperimentConfig`` -> RLlib ``AlgorithmConfig`` function). The run loop
that uses them is :mod:`bidirpen_ray.training`.
"""

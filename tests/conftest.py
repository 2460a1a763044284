"""Shared fixtures; tiers are marked by folder (unit, integration, learning, cluster)."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

TIERS = ("integration", "learning", "cluster")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        parts = Path(str(item.fspath)).parts
        for tier in TIERS:
            if tier in parts:
                item.add_marker(getattr(pytest.mark, tier))


#: Ray's auth settings: `bidirpen submit` / `jobs` set RAY_AUTH_MODE=token for their process
#: (a CLI talks to a token-auth cluster, cluster/jobs.py), which in-process CLI tests share.
_RAY_AUTH_ENV = ("RAY_AUTH_MODE", "RAY_AUTH_TOKEN", "RAY_AUTH_TOKEN_PATH")


@pytest.fixture(autouse=True)
def _ray_auth_env_restored() -> Iterator[None]:
    """Put Ray's auth variables back after every test: carried over, a later test's local
    ``ray.init`` starts a GCS that refuses its own unauthenticated client ("Failed to start
    GCS ... InvalidAuthToken"), as `pytest tests/unit tests/integration` did."""
    saved = {name: os.environ.get(name) for name in _RAY_AUTH_ENV}
    yield
    for name, value in saved.items():
        if value is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = value


@pytest.fixture(scope="module")
def mlflow_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A real MLflow tracking server on 127.0.0.1 (sqlite store), one per test module."""
    from support import mlflow_server as start_server

    with start_server(tmp_path_factory.mktemp("mlflow-server")) as uri:
        yield uri


@pytest.fixture(scope="session")
def ray_local() -> Iterator[None]:
    """A local Ray instance with 2 CPUs ("local mode" on a 2-core laptop), shut down at the end."""
    import ray

    # Keep test-run Ray sessions (and their auth token) out of the user's home directory.
    os.environ.setdefault("RAY_TMPDIR", "/tmp")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    try:
        yield
    finally:
        ray.shutdown()


@pytest.fixture(scope="session")
def pickcube_demo_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Four PickCube-v1 demos made in the test run by motion planning (CPU simulator), in
    ManiSkill's layout under ``<dir>/PickCube-v1/motionplanning/``: the ``pd_joint_pos``
    original ``trajectory.h5`` and its ``pd_joint_delta_pos`` conversion."""
    from bidirpen_ray.demos.motion_planning import generate_demos

    root = tmp_path_factory.mktemp("demos")
    generate_demos("PickCube-v1", 4, root, control_mode="pd_joint_delta_pos")
    return root


@pytest.fixture(scope="session")
def pickcube_demos(pickcube_demo_dir: Path) -> Path:
    """The ``pd_joint_delta_pos`` PickCube demo file (the training controller)."""
    return (
        pickcube_demo_dir
        / "PickCube-v1"
        / "motionplanning"
        / "trajectory.state.pd_joint_delta_pos.physx_cpu.h5"
    )

"""Every ``bidirpen`` command fed bad input: exit 2, one message naming the bad value, no traceback.

The command tree is walked with click's own introspection, and :data:`BAD_INPUTS` must hold rows
for every command found, hidden ones included: a new command fails
:func:`test_every_command_has_bad_inputs` until its rows are added here. Nothing in this table
starts Ray or a server; unreachable addresses are closed ports on 127.0.0.1 (port 9, discard).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import click
import pytest
from click.testing import CliRunner

from bidirpen_ray.cli import main
from bidirpen_ray.envs import registry

REPO = Path(__file__).resolve().parents[2]
QUICKSTART = str(REPO / "tune_configs" / "quickstart.yaml")
#: Nothing listens on 127.0.0.1:9 (the discard port) on a test machine.
DEAD = "http://127.0.0.1:9"
DEAD_GCS = "127.0.0.1:9"
#: Diffusion Policy on a ManiSkill task (the algorithm's own checks come after the task's).
DP = ["--env", "PickCube-v1", "--algo", "dp"]
SBATCH = ["--shared", "{tmp}/shared", "--mlflow-uri", "http://127.0.0.1:5000"]

#: command path -> [(arguments, text the one error message must contain)]. ``{tmp}`` is a
#: per-test folder holding the files of :func:`bad_files`.
BAD_INPUTS: dict[str, list[tuple[list[str], str]]] = {
    "train": [
        (["--config", "{tmp}/missing.yaml"], "missing.yaml does not exist"),
        (["--config", "{tmp}/broken.yaml"], "broken.yaml (line"),
        (["--config", "{tmp}/wrong_type.yaml"], "seed = 'three'"),
        (["--seed", "abc"], "'abc' is not a valid integer"),
        (["--env-steps", "-5"], "stop.env_steps = -5"),
        (["--algo", "nope"], "'nope' is not one of"),
        (["--variant", "nope"], "'nope' is not one of"),
        (["--env", "NoSuch-v1"], "'NoSuch-v1'"),
        (["--set", "nonsense.field=1"], "nonsense is not a known key"),
        (["--set", "penalty.omega_f=-1"], "penalty.omega_f = -1"),
        (["--set", "algorithm.rlpd.demo_fraction=1.5"], "demo_fraction"),
        (["--env", "RollBall-v1", "--algo", "rlpd"], "'RollBall-v1'"),
        (["--algo", "dp"], "has discrete actions: use a ManiSkill task"),
        ([*DP, "--set", "algorithm.dp.action_horizon=0"], "algorithm.dp.action_horizon = 0"),
        ([*DP, "--set", "algorithm.dp.obs_horizon=0"], "algorithm.dp.obs_horizon = 0"),
        ([*DP, "--set", "algorithm.dp.prediction_horizon=10"], "must be divisible by"),
        ([*DP, "--set", "algorithm.dp.num_inference_steps=101"], "must not exceed"),
        ([*DP, "--set", "algorithm.dp.self_imitation=false"], "set stop.iterations"),
        ([*DP, "--set", "env.demos={tmp}/no_demos.h5"], "no_demos.h5"),
        (["--tracking-uri", DEAD], DEAD),
        (["--tracking-uri", "sqlite:///{tmp}/no/such/dir/m.db"], "no/such/dir"),
        (["--tracking-uri", "sqlite://m.db"], "sqlite://m.db"),
    ],
    "tune": [
        (["--config", "{tmp}/missing.yaml"], "missing.yaml does not exist"),
        (["--set", "tune.num_samples=0"], "tune.num_samples = 0"),
        ([], "tune.search_space is empty"),
        (["--config", QUICKSTART, "--tracking-uri", DEAD], DEAD),
        (
            ["--config", QUICKSTART, "--no-tracking", "--resume", "--set", "name=never-ran"],
            "never-ran",
        ),
    ],
    "ablate": [
        (["--config", "{tmp}/missing.yaml"], "missing.yaml does not exist"),
        (["--set", "ablation.seeds=[]"], "ablation.seeds = []"),
        (["--set", "ablation.variants=[nope]"], "nope"),
        (["--tracking-uri", DEAD], DEAD),
        (["--no-tracking", "--resume", "--set", "name=never-ran"], "never-ran"),
    ],
    "quickstart": [
        (["--config", "{tmp}/missing.yaml"], "missing.yaml does not exist"),
        (["--config", QUICKSTART, "--set", "penalty.rho=-1"], "penalty.rho = -1"),
        (["--config", QUICKSTART, "--tracking-uri", DEAD], DEAD),
    ],
    "report": [
        (["--experiment", "x", "--tracking-uri", "sqlite:///{tmp}/absent.db"], "absent.db"),
        (["--experiment", "x", "--tracking-uri", DEAD], DEAD),
        (["--tracking-uri", DEAD], "--experiment"),
    ],
    "cluster up": [
        (["--workers", "-1"], "-1 is not in the range"),
        (["--cpus-per-node", "0"], "0 is not in the range"),
        (["--state-dir", "{tmp}/a_file"], "a_file is a file"),
        (["--state-dir", "{tmp}/recorded"], "already recorded"),
    ],
    "cluster down": [
        (["--state-dir", "{tmp}/empty"], "empty/cluster.json"),
        (["--state-dir", "{tmp}/corrupt"], "corrupt/cluster.json"),
    ],
    "cluster status": [
        (["--state-dir", "{tmp}/empty"], "empty/cluster.json"),
        (["--state-dir", "{tmp}/corrupt"], "corrupt/cluster.json"),
    ],
    "cluster sbatch": [
        ([*SBATCH, "--nodes", "0", "--", "bidirpen", "tune"], "0 is not in the range"),
        ([*SBATCH, "--bind", "nope", "--", "bidirpen", "tune"], "'nope' is not one of"),
        ([*SBATCH, "--signal-lead", "5", "--", "bidirpen", "tune"], "5 is not in the range"),
        ([*SBATCH], "Missing argument 'COMMAND...'"),
        (["--", "bidirpen", "tune"], "--shared"),
        (
            [*SBATCH, "--", "bidirpen", "tune", "--config", "{tmp}/missing.yaml"],
            "missing.yaml does not exist",
        ),
        ([*SBATCH, "--port-min", "70000", "--", "bidirpen", "tune"], "70000"),
        ([*SBATCH, "--time", "soon", "--", "bidirpen", "tune"], "soon"),
    ],
    "cluster record": [
        (["--file", "{tmp}/j.jsonl", "--job-id", "1", "--event", "nope"], "'nope' is not one of"),
        (["--file", "{tmp}/j.jsonl", "--event", "start"], "--job-id"),
    ],
    "cluster wait": [
        (["--address", "nohostport", "--nodes", "1"], "'nohostport' is not HOST:PORT"),
        (["--address", DEAD_GCS, "--nodes", "0"], "0 is not in the range"),
        (["--address", DEAD_GCS, "--nodes", "1", "--timeout", "1"], DEAD_GCS),
    ],
    "submit": [
        (["--address", DEAD, "--", "echo", "hi"], DEAD),
        (["--address", DEAD, "--working-dir", "{tmp}/missing_dir", "--", "echo"], "missing_dir"),
        (["--address", DEAD, "--cpus", "abc", "--", "echo"], "'abc' is not a valid float"),
        (["--address", "nonsense", "--", "echo"], "nonsense"),
    ],
    "jobs list": [
        (["--address", DEAD], DEAD),
        (["--address", "nonsense"], "nonsense"),
    ],
    "jobs wait": [
        (["--address", DEAD, "--timeout", "1", "some-job"], DEAD),
        (["--address", DEAD, "--timeout", "soon", "some-job"], "'soon' is not a valid float"),
    ],
    "jobs logs": [(["--address", DEAD, "some-job"], DEAD)],
    "jobs stop": [(["--address", DEAD, "some-job"], DEAD)],
    "demos generate": [
        (["--env", "NoSuch-v1", "--out", "{tmp}/d"], "'NoSuch-v1'"),
        (["--env", "PickCube-v1", "-n", "0"], "0 is not in the range"),
        (["--env", "PickCube-v1", "--out", "{tmp}/existing.h5"], "existing.h5 exists"),
        (
            ["--env", "PickCube-v1", "-n", "1", "--control-mode", "nope", "--out", "{tmp}/d"],
            "control mode 'nope' is not a controller",
        ),
    ],
    "demos info": [
        (["{tmp}/missing.h5"], "missing.h5"),
        (["{tmp}/notdemo.h5"], "notdemo"),
    ],
    "config show": [
        (["--config", "{tmp}/missing.yaml"], "missing.yaml does not exist"),
        (["--set", "a.b=1"], "a is not a known key"),
        (["--set", "seed"], "seed"),
    ],
    "config validate": [
        (["{tmp}/missing.yaml"], "missing.yaml does not exist"),
        (["{tmp}/broken.yaml"], "broken.yaml (line"),
        ([], "Missing argument"),
    ],
    "envs": [(["extra"], "unexpected extra argument (extra)")],
}


def _commands(group: click.Group, prefix: tuple[str, ...] = ()) -> Iterator[tuple[str, ...]]:
    ctx = click.Context(group)
    for name in group.list_commands(ctx):
        command = group.get_command(ctx, name)
        assert command is not None
        if isinstance(command, click.Group):
            yield from _commands(command, (*prefix, name))
        else:
            yield (*prefix, name)


def test_every_command_has_bad_inputs() -> None:
    commands = {" ".join(path) for path in _commands(main)}
    missing = sorted(commands - BAD_INPUTS.keys())
    assert not missing, f"add bad-input rows to BAD_INPUTS for: {missing}"
    assert not BAD_INPUTS.keys() - commands, "rows for commands that no longer exist"


@pytest.fixture
def bad_files(tmp_path: Path) -> Iterator[Path]:
    (tmp_path / "broken.yaml").write_text("seed: [1,\n")
    (tmp_path / "wrong_type.yaml").write_text("seed: three\n")
    (tmp_path / "notdemo.h5").write_bytes(b"not an hdf5 file")
    (tmp_path / "notdemo.json").write_text("{not json")
    (tmp_path / "existing.h5").write_bytes(b"")
    (tmp_path / "a_file").write_text("")
    (tmp_path / "empty").mkdir()
    (tmp_path / "corrupt").mkdir()
    (tmp_path / "corrupt" / "cluster.json").write_text("{truncated")
    (tmp_path / "recorded").mkdir()
    (tmp_path / "recorded" / "cluster.json").write_text(json.dumps({"pids": []}))
    # A generic ManiSkill id is registered on first use; keep that out of later tests.
    registered = dict(registry.ENV_REGISTRY)
    yield tmp_path
    registry.ENV_REGISTRY.clear()
    registry.ENV_REGISTRY.update(registered)


ROWS = [
    pytest.param(command, args, needle, id=f"{command}:{' '.join(args)[-60:]}")
    for command, rows in BAD_INPUTS.items()
    for args, needle in rows
]


@pytest.mark.parametrize(("command", "args", "needle"), ROWS)
def test_bad_input_is_one_clear_error(
    command: str, args: list[str], needle: str, bad_files: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(bad_files)  # a default sqlite:///mlflow.db or ray_results lands here
    argv = [*command.split(), *(a.replace("{tmp}", str(bad_files)) for a in args)]
    before = sorted(p.name for p in bad_files.iterdir())
    result = CliRunner().invoke(main, argv)
    output = result.output
    assert result.exit_code == 2, f"exit {result.exit_code} for {argv}:\n{output}"
    assert isinstance(result.exception, SystemExit), repr(result.exception)
    assert "Traceback" not in output, output
    assert needle.replace("{tmp}", str(bad_files)) in output, output
    errors = [line for line in output.splitlines() if line.lstrip().lower().startswith("error")]
    assert len(errors) <= 1, f"more than one error message:\n{output}"
    # Nothing created beside the inputs: no mlflow.db, no ray_results, no demo folder.
    created = sorted({p.name for p in bad_files.iterdir()} - set(before))
    assert created in ([], ["shared"]), f"bad input left {created} behind"

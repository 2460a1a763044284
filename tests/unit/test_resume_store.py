"""A resumed job records to the MLflow store it started with, or is refused
(docs/usage/tune-ablate-report.md, "Tracking (MLflow)" and "Resuming and continuing").

A restored Tuner records through the recorder pickled with the job's first run; a relative
``sqlite:///mlflow.db`` then named the *resuming* folder's file, and a job resumed from another
folder wrote its trials into a second store without a word.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from bidirpen_ray.config import load_config
from bidirpen_ray.tracking.store_check import absolute_tracking_uri
from bidirpen_ray.tune.runner import (
    TRACKING_STORE_FILE,
    ResumeStoreError,
    check_resume_store,
    experiment_path,
    record_tracking_store,
    with_absolute_tracking_uri,
)


@pytest.mark.parametrize(
    ("uri", "expected"),
    [
        ("sqlite:///mlflow.db", "sqlite:////work/runs/mlflow.db"),
        ("sqlite:///../other/mlflow.db", "sqlite:////work/other/mlflow.db"),
        ("sqlite:////abs/mlflow.db", "sqlite:////abs/mlflow.db"),
        ("mlruns", "/work/runs/mlruns"),
        ("file:///abs/mlruns", "file:///abs/mlruns"),
        ("http://127.0.0.1:5000", "http://127.0.0.1:5000"),
        ("postgresql://user@127.0.0.1/db", "postgresql://user@127.0.0.1/db"),
    ],
)
def test_relative_stores_resolve_against_the_given_folder(uri: str, expected: str) -> None:
    assert absolute_tracking_uri(uri, Path("/work/runs")) == expected


def _ablation(tmp_path: Path, *extra: str) -> object:
    return load_config(
        None, ["name=store-check", f"tune.storage_path={tmp_path / 'ray_results'}", *extra]
    )


def test_the_job_records_its_store_and_a_resume_naming_it_passes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    exp = with_absolute_tracking_uri(_ablation(tmp_path))  # type: ignore[arg-type]
    assert exp.tracking.tracking_uri == f"sqlite:///{tmp_path.resolve() / 'mlflow.db'}"
    path = experiment_path(exp, "ablation")
    record_tracking_store(exp, path)
    assert (path / TRACKING_STORE_FILE).exists()
    # The relative default from the same folder, and the absolute form, name the same store.
    check_resume_store(_ablation(tmp_path), "ablation")  # type: ignore[arg-type]
    check_resume_store(exp, "ablation")


def test_a_resume_from_another_folder_or_store_is_refused_with_the_uri_to_pass(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    first = tmp_path / "first"
    first.mkdir()
    monkeypatch.chdir(first)
    exp = _ablation(tmp_path)
    record_tracking_store(exp, experiment_path(exp, "ablation"))  # type: ignore[arg-type]
    stored = f"sqlite:///{first.resolve() / 'mlflow.db'}"

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    with pytest.raises(ResumeStoreError) as err:
        check_resume_store(_ablation(tmp_path), "ablation")  # type: ignore[arg-type]
    message = str(err.value)
    assert f"--tracking-uri {stored}" in message
    assert str(elsewhere.resolve() / "mlflow.db") in message
    with pytest.raises(ResumeStoreError, match="with tracking off"):
        check_resume_store(_ablation(tmp_path, "tracking.enabled=false"), "ablation")  # type: ignore[arg-type]
    # Nothing was created where the refused resume pointed.
    assert not (elsewhere / "mlflow.db").exists()


def test_a_job_started_without_tracking_resumes_only_without_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    off = _ablation(tmp_path, "tracking.enabled=false")
    record_tracking_store(off, experiment_path(off, "ablation"))  # type: ignore[arg-type]
    check_resume_store(off, "ablation")  # type: ignore[arg-type]
    with pytest.raises(ResumeStoreError, match="--no-tracking"):
        check_resume_store(_ablation(tmp_path), "ablation")  # type: ignore[arg-type]


def test_jobs_started_before_the_store_was_written_down_are_not_checked(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    exp = _ablation(tmp_path)
    experiment_path(exp, "ablation").mkdir(parents=True)  # type: ignore[arg-type]
    check_resume_store(exp, "ablation")  # type: ignore[arg-type]


def test_an_unreadable_store_file_is_an_error_naming_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    exp = _ablation(tmp_path)
    path = experiment_path(exp, "ablation")  # type: ignore[arg-type]
    path.mkdir(parents=True)
    (path / TRACKING_STORE_FILE).write_text("{not json")
    with pytest.raises(ResumeStoreError, match=TRACKING_STORE_FILE):
        check_resume_store(exp, "ablation")  # type: ignore[arg-type]

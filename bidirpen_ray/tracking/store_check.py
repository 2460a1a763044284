"""Is the MLflow tracking store there, before anything starts? (docs/usage/tune-ablate-report.md,
"Tracking (MLflow)")

MLflow's own client retries an unreachable server for minutes (urllib3 backoff, 7 tries) and a
``sqlite:///`` URI silently creates an empty store where it points. The CLI checks first, so an
unreachable server is one line within seconds, before Ray starts, and a read-only command
(``bidirpen report``) never creates a store as a side effect.

The check asks an MLflow server's ``/health`` endpoint (every ``mlflow server`` answers it) with
one short ``requests`` call: MLflow's REST client has no "try once" switch of its own.
"""

from __future__ import annotations

from pathlib import Path
from urllib.parse import unquote, urlparse

#: Seconds one health probe may take (connect + read); the bound set for the check is 10 s.
HEALTH_TIMEOUT_S = 5.0


class TrackingStoreError(RuntimeError):
    """The tracking store named by a URI cannot be used (message names the URI)."""


def sqlite_path(uri: str) -> Path | None:
    """The database file of a ``sqlite:`` URI (``sqlite:///rel.db``, ``sqlite:////abs.db``)."""
    if not uri.startswith("sqlite:"):
        return None
    rest = uri[len("sqlite:") :]
    if rest.startswith("///"):
        return Path(unquote(rest[3:]))
    raise TrackingStoreError(
        f"tracking URI {uri!r}: a SQLite store is written sqlite:///relative/path.db or "
        "sqlite:////absolute/path.db"
    )


def file_store_path(uri: str) -> Path | None:
    """The folder of a file store (``file:///abs`` or a plain path), else None."""
    parsed = urlparse(uri)
    if parsed.scheme == "file":
        return Path(unquote(parsed.path))
    if parsed.scheme == "":
        return Path(uri)
    return None


def absolute_tracking_uri(uri: str, base: Path | None = None) -> str:
    """``uri`` with a relative SQLite file or file-store folder resolved against ``base`` (this
    process's working folder by default); other URIs unchanged.

    A resumed Tune job records through the MLflow recorder pickled with its first run, so a
    relative ``sqlite:///mlflow.db`` named whatever ``mlflow.db`` the *resuming* process's folder
    held: a job resumed from another folder wrote its trials into a second store, silently.
    Stored absolute, the URI names the one store wherever the job goes on.

    >>> absolute_tracking_uri("sqlite:///runs/mlflow.db", Path("/work"))
    'sqlite:////work/runs/mlflow.db'
    >>> absolute_tracking_uri("http://127.0.0.1:5000", Path("/work"))
    'http://127.0.0.1:5000'
    """
    root = Path.cwd() if base is None else base
    db = sqlite_path(uri)
    if db is not None:
        if str(db) == ":memory:" or db.is_absolute():
            return uri
        return f"sqlite:///{(root / db).resolve()}"
    folder = file_store_path(uri)
    if folder is not None and not folder.is_absolute():
        return str((root / folder).resolve())
    return uri


def check_server(uri: str, timeout: float = HEALTH_TIMEOUT_S) -> None:
    """Raise :class:`TrackingStoreError` unless the MLflow server at ``uri`` answers ``/health``."""
    import requests

    url = uri.rstrip("/") + "/health"
    try:
        response = requests.get(url, timeout=timeout)
    except requests.RequestException as err:
        reason = type(err).__name__
        if isinstance(err, requests.ConnectionError):
            reason = "connection refused or host unreachable"
        elif isinstance(err, requests.Timeout):
            reason = f"no answer within {timeout:.0f} s"
        raise TrackingStoreError(
            f"MLflow tracking server {uri} is unreachable ({reason}); start it (e.g. "
            "`mlflow server --host 127.0.0.1 --port 5000`), or pass another --tracking-uri, "
            "or --no-tracking"
        ) from None
    if response.status_code != 200:
        raise TrackingStoreError(
            f"MLflow tracking server {uri} answered {url} with HTTP {response.status_code}; "
            "is it an MLflow server?"
        )


def check_tracking_store(uri: str, *, create: bool) -> None:
    """Check that the store at ``uri`` can be used, without creating anything.

    Args:
        uri: An MLflow tracking URI.
        create: Whether the caller records runs (a missing SQLite file / file store is then
            created by MLflow, but its folder must exist); False for read-only commands, which
            need the store to exist.

    Raises:
        TrackingStoreError: The server does not answer, or the file/folder is missing.
    """
    scheme = urlparse(uri).scheme
    if scheme in ("http", "https"):
        check_server(uri)
        return
    path = sqlite_path(uri) or file_store_path(uri)
    if path is None:
        return  # another MLflow backend (databricks, postgresql, ...): MLflow reports its errors
    if path.exists():
        if uri.startswith("sqlite:") and path.is_dir():
            raise TrackingStoreError(f"tracking URI {uri!r}: {path} is a folder, not a database")
        return
    if not create:
        raise TrackingStoreError(
            f"no MLflow store at {path} (tracking URI {uri!r}); pass the --tracking-uri the runs "
            "were recorded with"
        )
    parent = path.parent
    if uri.startswith("sqlite:") and not parent.exists():  # SQLite creates no folders
        raise TrackingStoreError(
            f"tracking URI {uri!r}: folder {parent} does not exist (create it, or choose another "
            "--tracking-uri)"
        )

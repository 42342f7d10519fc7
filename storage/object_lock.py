"""The run lock of an OUT in S3: a lock object `OUT/.lock` created with a conditional put.

A local OUT is locked with flock on OUT/.lock (pipeline/run.py), which the kernel releases when the
driver dies. Object storage has no such lock: the driver creates the lock object with `If-None-Match: *`,
which S3 (and S3-compatible servers that implement it, such as moto and MinIO) refuses with 412 when the
object exists, so exactly one of two runs starting together gets it. The object holds the run's id, host,
pid and start time; it is deleted when the run ends, only if it still holds this run's id.

A driver killed with SIGKILL cannot delete its lock: the next run is refused with an error that names the
lock object, what it says about the run that holds it, and how to remove it once that run is known to be
dead (`aws s3 rm s3://.../.lock`). No run ever breaks a lock on its own (a lock's age proves nothing: a
slow run holds an old one).

pyarrow's S3FileSystem cannot make a conditional put, so this uses boto3 (the `s3` extra of the package).
Its client reads the same AWS variables as storage/fs.py (AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY,
AWS_SESSION_TOKEN, AWS_REGION, AWS_ENDPOINT_URL_S3 / AWS_ENDPOINT_URL); nothing here writes them.
"""

from __future__ import annotations

import json
import os
import socket
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from typing import Any

from storage.errors import RunError
from storage.objects import ObjectPath

MAX_LOCK_BYTES = 4096  # a lock object is a few hundred bytes of JSON; a larger one is not ours: refused


def _client() -> Any:
    try:
        import boto3
    except ImportError:
        raise RunError("OUT in S3 needs boto3 for its run lock: pip install 'oval-prompt[s3]'") from None
    return boto3.client("s3")


def _bucket_key(lock: ObjectPath) -> tuple[str, str]:
    scheme, rest = lock.uri.split("://", 1)
    if scheme != "s3" or "/" not in rest:
        raise RunError(f"{lock.uri}: a run lock in object storage needs an s3:// OUT inside a bucket")
    bucket, key = rest.split("/", 1)
    return bucket, key


def _error_code(exc: Exception) -> str:
    response = getattr(exc, "response", None) or {}
    return str((response.get("Error") or {}).get("Code", ""))


def describe_lock(lock: ObjectPath) -> str:
    """What the lock object says about the run that holds it, bounded and defanged (it is the server's)."""
    try:
        data = lock.read_bytes(MAX_LOCK_BYTES)
    except RunError as exc:
        return str(exc)
    except OSError:
        return "it could not be read"
    try:
        info = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        return "it is not an oval lock (not JSON)"
    if not isinstance(info, dict):
        return "it is not an oval lock"
    parts = [f"{k} {str(info.get(k))[:80]!r}" for k in ("run", "host", "pid", "started") if k in info]
    return "held by " + ", ".join(parts) if parts else "it is not an oval lock"


def held_by(lock: ObjectPath) -> str | None:
    """The run id in the lock object, or None when there is none (absent, unreadable, too large)."""
    try:
        info = json.loads(lock.read_bytes(MAX_LOCK_BYTES).decode("utf-8"))
    except (FileNotFoundError, RunError, OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    run = info.get("run") if isinstance(info, dict) else None
    return run if isinstance(run, str) else None


def acquire(lock: ObjectPath, run_id: str, out: str) -> None:
    """Create the lock object, or raise a RunError naming it when another run holds it."""
    bucket, key = _bucket_key(lock)
    body = json.dumps({"run": run_id, "host": socket.gethostname(), "pid": os.getpid(),
                       "started": datetime.now(UTC).isoformat(timespec="seconds")}).encode()
    client = _client()
    try:
        client.put_object(Bucket=bucket, Key=key, Body=body, IfNoneMatch="*")
    except Exception as exc:  # botocore's ClientError; botocore is imported only with boto3
        code = _error_code(exc)
        if code in ("PreconditionFailed", "ConditionalRequestConflict", "412", "409"):
            raise RunError(
                f"another `oval label` is writing to {out}: its lock object {lock.uri} exists "
                f"({describe_lock(lock)}); if that run is dead (killed), remove the lock object "
                f"(aws s3 rm {lock.uri}) and run again with --resume") from None
        raise RunError(f"cannot create the run lock {lock.uri}: {code or type(exc).__name__}: "
                       f"{str(exc)[:300]}") from None


def release(lock: ObjectPath, run_id: str) -> None:
    """Delete the lock object if it still holds this run's id (one removed by hand and taken by another
    run stays)."""
    holder = held_by(lock)
    if holder != run_id:
        print(f"warning: the run lock {lock.uri} no longer holds this run ({run_id}); left as it is",
              file=sys.stderr)
        return
    bucket, key = _bucket_key(lock)
    try:
        _client().delete_object(Bucket=bucket, Key=key)
    except Exception as exc:  # botocore's ClientError
        print(f"warning: could not remove the run lock {lock.uri}: {_error_code(exc) or exc}", file=sys.stderr)


@contextmanager
def object_run_lock(lock: ObjectPath, run_id: str, out: str) -> Iterator[None]:
    """Hold the lock object for the body's duration."""
    acquire(lock, run_id, out)
    try:
        yield
    finally:
        release(lock, run_id)

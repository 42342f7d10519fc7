"""A real S3-compatible HTTP server for tests: moto's standalone server on 127.0.0.1, and the AWS variables
that point at it (a random secret, so that a test can grep what was written for it)."""

from __future__ import annotations

import secrets
import socket
from collections.abc import Iterator
from contextlib import contextmanager

import pyarrow.fs as pafs


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def moto_s3() -> Iterator[dict[str, str]]:
    """Start the server; yield the AWS variables for it (not yet set in the environment)."""
    from moto.server import ThreadedMotoServer

    port = _free_port()
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    try:
        yield {"AWS_ACCESS_KEY_ID": "oval-test-key", "AWS_SECRET_ACCESS_KEY": "s3cr3t-" + secrets.token_hex(16),
               "AWS_ENDPOINT_URL_S3": f"http://127.0.0.1:{port}", "AWS_REGION": "us-east-1"}
    finally:
        server.stop()


@contextmanager
def moto_s3_env(*buckets: str) -> Iterator[dict[str, str]]:
    """Start the server, set its AWS variables in this process's environment (undone after) and make the
    buckets; yield the variables."""
    import pytest

    with moto_s3() as env, pytest.MonkeyPatch.context() as mp:
        for key, value in env.items():
            mp.setenv(key, value)
        for bucket in buckets:
            admin_fs(env).create_dir(bucket)
        yield env


def admin_fs(env: dict[str, str]) -> pafs.S3FileSystem:
    """A filesystem on the server that may create buckets (the tests' own, not the code's)."""
    return pafs.S3FileSystem(endpoint_override=env["AWS_ENDPOINT_URL_S3"].removeprefix("http://"), scheme="http",
                             region=env["AWS_REGION"], access_key=env["AWS_ACCESS_KEY_ID"],
                             secret_key=env["AWS_SECRET_ACCESS_KEY"], allow_bucket_creation=True)


def all_objects(fs: pafs.FileSystem, bucket: str) -> list[pafs.FileInfo]:
    """Every object in the bucket (folder markers too)."""
    return [i for i in fs.get_file_info(pafs.FileSelector(bucket, recursive=True)) if i.type == pafs.FileType.File]

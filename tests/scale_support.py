"""Shared fixtures for the scale-out tests: one local S3 server (moto) and one Ray per session.

Imported by the test modules (`from scale_support import ...`); the server and Ray are
process-wide singletons, so several modules share them.
"""
from __future__ import annotations

import atexit
import os
import shutil
import socket
import uuid

import pytest

from conftest import SAMPLE_PANORAMAS as PANORAMAS

_server = None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_s3() -> str:
    """Start moto's S3 server (once), point AWS_* at it and return the endpoint URL."""
    global _server
    if _server is None:
        import logging
        from moto.server import ThreadedMotoServer
        logging.getLogger("werkzeug").setLevel(logging.ERROR)  # one log line per request otherwise
        port = _free_port()
        _server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
        _server.start()
        atexit.register(_server.stop)
        # The same variables a user sets for a real S3 or MinIO endpoint; subprocesses and Ray
        # workers inherit them.
        os.environ.update({
            "AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing",
            "AWS_SESSION_TOKEN": "testing", "AWS_DEFAULT_REGION": "us-east-1",
            "AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}",
        })
    return os.environ["AWS_ENDPOINT_URL"]


def new_bucket() -> str:
    """A fresh, empty bucket on the local server: 's3://name'."""
    import boto3
    name = "t-" + uuid.uuid4().hex[:12]
    boto3.client("s3", endpoint_url=start_s3()).create_bucket(Bucket=name)
    return f"s3://{name}"


def start_ray():
    """One local Ray with 2 CPUs for the whole session (started after S3, so workers see AWS_*)."""
    start_s3()
    from datagen.runtime.executor import ray_init
    ray = ray_init(None, 2)
    return ray


@pytest.fixture(scope="session")
def s3_endpoint():
    return start_s3()


@pytest.fixture
def bucket(s3_endpoint):
    return new_bucket()


@pytest.fixture(scope="session")
def ray_session():
    pytest.importorskip("ray")
    ray = start_ray()
    yield ray
    ray.shutdown()  # before pytest's summary: the raylet writes to our stderr while it lives


@pytest.fixture(scope="module")
def panos(tmp_path_factory):
    """Three of the sample panoramas in a folder of their own."""
    src = tmp_path_factory.mktemp("panos")
    for p in sorted(PANORAMAS.glob("*.jpg"))[:3]:
        shutil.copy(p, src / p.name)
    return src

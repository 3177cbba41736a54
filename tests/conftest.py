"""Shared test fixtures and helpers.

The sample panoramas are the five the package ships (datagen/data/panoramas), so a fresh clone runs
the same checks on the same pictures as a checkout beside ../shared. Test modules that need the
folder at import time (parametrisation) import it: `from conftest import ...`.

The scale-out fixtures: one local S3 server (moto) and one Ray per session, process-wide
singletons shared by every module that asks for them (pytest finds them here; nothing imports them).
"""
from __future__ import annotations

import atexit
import os
import shutil
import signal
import socket
import uuid
from pathlib import Path

import pytest


def pytest_configure(config):
    """The interrupt tests send SIGINT / SIGHUP to the commands they start, as a terminal would. A
    suite started in the background (`cmd &` ignores SIGINT) or under nohup (SIGHUP) would pass the
    ignored signals on to every command, and those tests would wait for exits that never come: the
    pytest process (not a worker that imports this module) takes them back; each child gets the
    default at exec."""
    for sig in (signal.SIGINT, signal.SIGHUP):
        if signal.getsignal(sig) == signal.SIG_IGN:
            signal.signal(sig, signal.default_int_handler if sig == signal.SIGINT else signal.SIG_DFL)
    if int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")) > 1:
        one_torch_thread()


# How `make test` shares the work (--dist loadgroup --no-loadscope-reorder): a file per worker at a
# time, in collection order, except the tests on Ray, which all go to one worker (each worker that
# ran one would start a Ray of its own, ~5 s, whose processes then idle beside the other tests).
# The files that run longest are handed out first: a long file near the end would leave the other
# core idle; longest first, the rest in their usual order, evens the finish.
LONGEST_FIRST = ("test_pair_scale.py", "test_train.py", "test_pair_order.py", "test_index_store.py",
                 "test_executor.py", "test_interrupt.py", "test_camera_views.py", "test_resume.py",
                 "test_disk_full.py", "test_overlap.py", "test_verify.py", "test_storage.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: a file's tests keep their order
    for item in items:
        item.add_marker(pytest.mark.xdist_group("ray" if "ray_session" in item.fixturenames else item.path.name))


def one_torch_thread() -> None:
    """Under pytest-xdist each worker is a process per core: torch's intra-op threads on top of that
    oversubscribe the cores, and its spinning threads then crawl (test_train.py took 275 s beside
    other workers' tests, 31 s on a quiet core). Every torch.set_num_threads(n) here means 1."""
    import torch
    real = torch.set_num_threads
    if getattr(real, "one_thread", False):
        return

    def one(n: int) -> None:
        real(1)
    one.one_thread = True
    torch.set_num_threads = one
    real(1)


ROOT = Path(__file__).resolve().parents[1]
SAMPLE_PANORAMAS = ROOT / "datagen" / "data" / "panoramas"


def sample_dir() -> Path:
    """The folder of sample panoramas."""
    return SAMPLE_PANORAMAS


def sample_panorama(name: str = "interior") -> Path:
    """The path of one sample panorama by name (city, courtyard, forest, interior, studio)."""
    return SAMPLE_PANORAMAS / f"{name}.jpg"


def sample_panorama_files() -> list[Path]:
    return sorted(SAMPLE_PANORAMAS.glob("*.jpg"))


@pytest.fixture(scope="session")
def sample_panoramas() -> Path:
    """The folder of sample panoramas (see the module docstring)."""
    return SAMPLE_PANORAMAS


@pytest.fixture(scope="module")
def panos(tmp_path_factory):
    """Three of the sample panoramas in a folder of their own."""
    src = tmp_path_factory.mktemp("panos")
    for p in sample_panorama_files()[:3]:
        shutil.copy(p, src / p.name)
    return src


def live_members(pgid: int) -> list[int]:
    """Processes of a process group that are not zombies (reaping one is up to init)."""
    out = []
    for d in Path("/proc").iterdir():
        try:
            stat = (d / "stat").read_text()
        except (OSError, ValueError):
            continue
        fields = stat.rsplit(")", 1)[1].split()  # state, ppid, pgrp, ...
        if int(fields[2]) == pgid and fields[0] != "Z":
            out.append(int(d.name))
    return out


def pid_alive(pid: int) -> bool:
    """A process that exists and is not a zombie."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


# ---- one local S3 server and one Ray per session ----------------------------------------------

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


@pytest.fixture(scope="session")
def s3_endpoint():
    return start_s3()


@pytest.fixture
def bucket(s3_endpoint):
    return new_bucket()


@pytest.fixture(scope="session")
def ray_session():
    """One local Ray with 2 CPUs for the whole session (started after S3, so workers see AWS_*).
    Ray is a test dependency (pyproject's `test` extra): without it the Ray tests fail, they do
    not skip, so a byte-identity check can never silently drop out of a run."""
    try:
        import ray  # noqa: F401
    except ImportError as e:
        pytest.fail(f"Ray is a test dependency (pip install -e '.[test]'): {e}", pytrace=False)
    start_s3()
    from datagen.runtime.executor import ray_init
    ray = ray_init(None, 2)
    yield ray
    ray.shutdown()  # before pytest's summary: the raylet writes to our stderr while it lives


# The pair tests' data-folder fixtures (defined in pair_support, which reads SAMPLE_PANORAMAS above).
from pair_support import street_dir, streets_dir  # noqa: E402, F401

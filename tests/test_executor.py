"""map_units: local and Ray give the same results in unit order; Ray bounds in-flight work and retries."""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import pytest

from datagen import DatagenError
from datagen.executor import map_units
from scale_support import ray_session  # noqa: F401  (fixture)

# Ray workers cannot import this test module: ship its functions by value.
try:
    from ray import cloudpickle
    cloudpickle.register_pickle_by_value(sys.modules[__name__])
except ImportError:  # pragma: no cover - the Ray tests skip
    pass


def slow_square(n: int) -> tuple[int, int]:
    time.sleep((n * 7 % 5) * 0.01)  # completions come back out of order
    return n, n * n


def mark_start(args) -> int:
    folder, i = args
    Path(folder, f"start-{i}").touch()
    return i


def flaky(args) -> str:
    """Fails the first time a unit runs (a marker file remembers), succeeds after."""
    folder, i, how = args
    marker = Path(folder, f"tried-{i}")
    if i % 2 == 1 and not marker.exists():
        marker.touch()
        if how == "crash":
            os._exit(1)  # the worker process dies
        raise RuntimeError(f"transient failure of unit {i}")
    return f"ok-{i}"


def user_error(args) -> None:
    folder, i = args
    Path(folder, f"attempt-{i}-{time.monotonic_ns()}").touch()
    raise DatagenError(f"pano-{i}.jpg: not an equirectangular image")


def test_local_and_ray_identical_in_order(ray_session):
    units = list(range(12))
    expected = [(n, n * n) for n in units]
    seen = []
    assert list(map_units(slow_square, units, 1)) == expected
    assert list(map_units(slow_square, units, 2)) == expected
    assert list(map_units(slow_square, units, 2, seen.append, executor="ray")) == expected
    assert sorted(seen) == expected  # on_done saw every unit once (in completion order)


def test_ray_bounds_in_flight(ray_session, tmp_path):
    """A slow consumer: never more than max_in_flight units past the last one it took."""
    m = 3
    started_when_taken = []
    for k, i in enumerate(map_units(mark_start, [(str(tmp_path), i) for i in range(16)], 2,
                                    executor="ray", max_in_flight=m)):
        assert i == k
        time.sleep(0.1)  # plenty of time for every unit to run if nothing held them back
        started_when_taken.append(len(list(tmp_path.glob("start-*"))))
    assert all(s <= k + m for k, s in enumerate(started_when_taken)), started_when_taken
    assert started_when_taken[-1] == 16


@pytest.mark.parametrize("how", ["raise", "crash"])
def test_ray_retries_a_failing_unit(ray_session, tmp_path, how):
    units = [(str(tmp_path), i, how) for i in range(4)]
    assert list(map_units(flaky, units, 2, executor="ray", retries=2)) == [f"ok-{i}" for i in range(4)]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tried-1", "tried-3"]  # they did fail once


def test_ray_gives_up_after_retries(ray_session, tmp_path):
    with pytest.raises(DatagenError, match="unit 1 failed after 1 attempts.*transient failure of unit 1"):
        list(map_units(flaky, [(str(tmp_path), i, "raise") for i in range(2)], 2, executor="ray", retries=0))


def test_ray_does_not_retry_user_errors(ray_session, tmp_path):
    with pytest.raises(DatagenError, match="pano-0.jpg: not an equirectangular image"):
        list(map_units(user_error, [(str(tmp_path), 0)], 1, executor="ray", retries=2))
    assert len(list(tmp_path.glob("attempt-0-*"))) == 1


def test_ray_missing_is_a_clear_error(monkeypatch):
    import datagen.executor as ex
    monkeypatch.setitem(sys.modules, "ray", None)  # as if `pip install .[ray]` was not run
    with pytest.raises(DatagenError, match=r"needs Ray: pip install"):
        list(ex.map_units(abs, [1, 2], 2, executor="ray"))


def test_unknown_executor():
    with pytest.raises(DatagenError, match="unknown executor 'spark'"):
        map_units(abs, [1], executor="spark")


def fail_first_else_sleep(args) -> int:
    folder, i = args
    if i == 0:
        raise ValueError("unit 0 is broken")
    time.sleep(0.5)
    Path(folder, f"ran-{i}").touch()
    return i


def test_local_pool_fails_fast_without_running_the_queue(tmp_path):
    units = [(str(tmp_path), i) for i in range(12)]
    with pytest.raises(ValueError, match="unit 0 is broken"):
        list(map_units(fail_first_else_sleep, units, workers=2))
    # queued units are cancelled: only those already handed to a worker may still run
    time.sleep(1.5)
    assert len(list(tmp_path.glob("ran-*"))) < 8

"""The executor never changes the bytes: render and pair give identical folders with one local worker
and on Ray. (1 vs 2 local workers: tests/test_render.py::test_worker_count_does_not_change_a_byte and
tests/test_pair.py::test_determinism_workers_and_bytes; not run a second time here.)"""
from __future__ import annotations

import hashlib
from pathlib import Path

from datagen.pairs.stage import pair_dataset
from datagen.views.render import render_dataset
from datagen.shards.verify import verify_dataset


def tree(d: Path) -> dict[str, str]:
    """relative path -> sha256 of every file under d."""
    return {str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(d.rglob("*")) if p.is_file()}


def _build(panos, out, **kw):
    render_dataset(panos, out, views_per_pano=4, size=64, panos_per_shard=1, progress=False, **kw)
    pair_dataset(out, test_pairs=2, shard_size=4, progress=False, **kw)
    return tree(out)


def test_one_worker_and_ray_give_identical_bytes(panos, tmp_path, ray_session):
    one = _build(panos, tmp_path / "w1", workers=1)
    ray = _build(panos, tmp_path / "ray", workers=2, executor="ray")
    assert any(k.startswith("views/") for k in one) and any(k.startswith("pairs/") for k in one)
    assert len([k for k in one if k.startswith("views/")]) == 3  # 3 units: Ray really splits the work
    assert one == ray
    assert verify_dataset(tmp_path / "ray", deep=True).ok

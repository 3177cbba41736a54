"""Byte identity of `datagen pair` against another tree (e.g. `git archive main | tar -x -C REF`).

For each configuration (shard store on rendered views: natural and a mix, with and without cross
pairs; index store on street views: natural, a mix, many units and one), the same views folder
is paired by REF's datagen and by this tree's (PYTHONPATH, one process each) and compared: every
pair shard byte for byte; pairs.parquet's table (REF: whatever layout it writes; here the folder
of parts) read as one table: the same columns, types, rows, values and order; dataset.json's pair
section except the record of pairs.parquet. Exit 1 on any difference.

    .venv/bin/python bench/pair_identity.py --ref /tmp/main-tree [--workers 2]
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pyarrow.parquet as pq

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
import conftest  # noqa: E402, F401  (first: it defines the sample folder pair_support reads)
from pair_support import KW, SMALL, make_views_dir, street, street_views, write_views_dir  # noqa: E402

RENDERED = dict(max_translation=10, pairs_per_pano=8, cross_pairs_per_pano=8, test_pairs=30, shard_size=40,
                progress=False, seed=5)
CONFIGS = [
    ("shards, natural, cross pairs", "street", RENDERED),
    ("shards, mix, cross pairs", "street", {**RENDERED, "overlap_mix": "large=0.8,small=0.1,none=0.1"}),
    ("shards, no cross pairs", "street", {**RENDERED, "max_translation": None, "cross_pairs_per_pano": None}),
    ("index, natural, many units", "streets", {**KW, **SMALL}),
    ("index, balanced, many units", "streets", {**KW, **SMALL, "overlap_mix": "balanced"}),
    ("index, natural, one unit", "streets", KW),
]
RUN = "import json, sys; from datagen.pairs.stage import pair_dataset; pair_dataset(sys.argv[1], **json.loads(sys.argv[2]))"


def pair(tree: Path, d: Path, kw: dict) -> None:
    env = {"PYTHONPATH": str(tree), "PATH": "/usr/bin:/bin"}
    r = subprocess.run([sys.executable, "-c", RUN, str(d), json.dumps(kw)], env=env, capture_output=True, text=True)
    if r.returncode:
        sys.exit(f"pair with {tree} failed:\n{r.stderr[-2000:]}")


def pair_section(d: Path) -> dict:
    doc = json.loads((d / "dataset.json").read_text())["pair"]
    return {k: v for k, v in doc.items() if k not in ("pairs_parquet", "pairs_parquet_sha256")}


def compare(ref: Path, new: Path) -> list[str]:
    bad = []
    a = sorted(p.name for p in (ref / "pairs").glob("*.tar")) if (ref / "pairs").is_dir() else []
    b = sorted(p.name for p in (new / "pairs").glob("*.tar")) if (new / "pairs").is_dir() else []
    if a != b:
        bad.append(f"pair shards differ: {a} vs {b}")
    bad += [f"pairs/{n}: bytes differ" for n in a if n in b and
            (ref / "pairs" / n).read_bytes() != (new / "pairs" / n).read_bytes()]
    ta, tb = pq.read_table(ref / "pairs.parquet"), pq.read_table(new / "pairs.parquet")
    if ta.schema.remove_metadata() != tb.schema.remove_metadata():
        bad.append(f"pairs.parquet columns differ:\n{ta.schema}\nvs\n{tb.schema}")
    elif not ta.equals(tb):
        bad.append("pairs.parquet rows differ")
    if pair_section(ref) != pair_section(new):
        bad.append("dataset.json's pair section differs (beyond the record of pairs.parquet)")
    return bad


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ref", type=Path, required=True, help="the other tree (its datagen/ is imported)")
    ap.add_argument("--workers", type=int, default=2, help="this tree's workers (REF runs with 1)")
    a = ap.parse_args()
    failed = 0
    with tempfile.TemporaryDirectory(prefix="pair-identity-") as tmp:
        tmp = Path(tmp)
        src = {"street": make_views_dir(tmp / "street", street(), views_per_pano=12),
               "streets": write_views_dir(tmp / "streets", street_views(400, 6), row_group=1000)}
        for k, (name, views, kw) in enumerate(CONFIGS):
            ref, new = tmp / f"ref{k}", tmp / f"new{k}"
            shutil.copytree(src[views], ref)
            shutil.copytree(src[views], new)
            pair(a.ref.resolve(), ref, {**kw, "workers": 1})
            pair(ROOT, new, {**kw, "workers": a.workers})
            bad = compare(ref, new)
            rows = pq.read_table(new / "pairs.parquet").num_rows
            shards = len(list((new / "pairs").glob("*.tar"))) if (new / "pairs").is_dir() else 0
            print(f"{'SAME' if not bad else 'DIFFERENT':9s} {name}: {rows} pairs, {shards} pair shards"
                  + "".join(f"\n          {b}" for b in bad), flush=True)
            failed += bool(bad)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

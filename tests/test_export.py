"""`datagen export extremerotation`: loaded as the reference dataloader does, ground truth recomputed."""
from __future__ import annotations

import json
import os
import re

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from datagen import DatagenError
from datagen import geometry as geo
from datagen.cli import app
from datagen.pairs.stage import pair_dataset

from pair_support import make_views_dir, rewrite_pairs, street


@pytest.fixture(scope="module")
def paired(tmp_path_factory):
    d = make_views_dir(tmp_path_factory.mktemp("exp"), street(n=6, scenes=3), views_per_pano=6)
    pair_dataset(d, max_translation=10, pairs_per_pano=6, cross_pairs_per_pano=4, test_pairs=12,
                 shard_size=10, workers=1, progress=False)
    return d


def test_export_matches_reference_loader(paired, tmp_path):
    dest = tmp_path / "er"
    res = CliRunner().invoke(app, ["export", "extremerotation", str(paired), "--dest", str(dest)])
    assert res.exit_code == 0, res.output
    pairs = pq.read_table(paired / "pairs.parquet").to_pylist()
    views = {v["view_id"]: v for v in pq.read_table(paired / "views.parquet").to_pylist()}
    for split in ("train", "test"):
        # exactly how RuojinCai/ExtremeRotation_code's RotationDataset reads it
        d = np.load(dest / f"{split}_pair_rotation.npy", allow_pickle=True).item()
        ours = sorted((r for r in pairs if r["split"] == split), key=lambda r: (r["shard"], r["index"]))
        assert list(d) == list(range(len(ours))) and len(ours) > 0
        for i, r in zip(range(len(d)), ours):
            img1, img2 = d[i]["img1"], d[i]["img2"]
            assert img1["path"] == f"{r['pano1']}/{r['view1']}.jpg"
            assert img2["path"] == f"{r['pano2']}/{r['view2']}.jpg"
            m1 = geo.reference_matrix(img1["x"], img1["y"])
            m2 = geo.reference_matrix(img2["x"], img2["y"])
            np.testing.assert_allclose(geo.reference_to_opencv(m2 @ m1.T), np.reshape(r["rotation"], (3, 3)),
                                       atol=1e-9)
            for img, vid in ((img1, r["view1"]), (img2, r["view2"])):
                v = views[vid]
                with open(paired / v["shard"], "rb") as f:
                    f.seek(v["offset"])
                    want = f.read(v["size"])
                assert (dest / img["path"]).read_bytes() == want
                assert os.path.join(str(dest), img["path"]).endswith(".jpg")
    assert any(r["pano1"] != r["pano2"] for r in pairs)
    # refuses to overwrite silently, works with --overwrite
    with pytest.raises(DatagenError, match="already holds an export"):
        from datagen.shards.export import export_extremerotation
        export_extremerotation(paired, dest)
    export_extremerotation(paired, dest, overwrite=True)


def test_export_errors(tmp_path):
    from datagen.shards.export import export_extremerotation
    with pytest.raises(DatagenError, match=r"pairs\.parquet: does not exist"):
        export_extremerotation(tmp_path, tmp_path / "out")
    res = CliRunner().invoke(app, ["export", "extremerotation", str(tmp_path), "--dest", str(tmp_path / "o")])
    assert res.exit_code == 2 and "error:" in res.output


def _copy(src, dst):
    import shutil
    shutil.copytree(src, dst)
    return dst


def _export(*args):
    return CliRunner().invoke(app, ["export", "extremerotation", *map(str, args)])


def test_export_checks_every_view_it_copies(tmp_path):
    """Two view shards of the same size swapped by name (tars are padded to 10,240-byte records), or
    one byte changed in the middle of a JPEG: the views read are not the ones the labels describe.
    Each is one line (exit 2) naming the view, before the export's npy files are written."""
    d = make_views_dir(tmp_path / "d", street(n=6, scenes=3), views_per_pano=6, per_shard=12)
    pair_dataset(d, max_translation=10, pairs_per_pano=6, cross_pairs_per_pano=4, test_pairs=12,
                 shard_size=10, workers=1, progress=False)
    a, b = d / "views" / "views-000000.tar", d / "views" / "views-000001.tar"
    assert a.stat().st_size == b.stat().st_size  # the case sizes cannot tell apart
    saved = a.read_bytes()
    a.write_bytes(b.read_bytes())
    b.write_bytes(saved)
    res = _export(d, "--dest", tmp_path / "e1")
    assert res.exit_code == 2 and "error:" in res.output and "rerun datagen render" in res.output, res.output
    assert not (tmp_path / "e1" / "train_pair_rotation.npy").exists()
    b.write_bytes(a.read_bytes())
    a.write_bytes(saved)
    views = pq.read_table(d / "views.parquet").to_pylist()
    v = next(r for r in views if r["shard"] == "views/views-000000.tar")
    data = bytearray(saved)
    data[v["offset"] + v["size"] // 2] ^= 0x04
    a.write_bytes(bytes(data))
    res = _export(d, "--dest", tmp_path / "e2")
    assert res.exit_code == 2 and re.search(rf"view {v['view_id']} at offset {v['offset']}: crc32 [0-9a-f]{{8}}, its "
                                            r"manifest records [0-9a-f]{8}", res.output), res.output


def test_export_resume_checks_what_dest_holds(paired, tmp_path):
    """A --dest holding part of another dataset's export (same file names, same sizes, other
    pictures) is refused; a resumed export of the same dataset rewrites an image whose content is
    not the view's, whatever its size; a --dest holding other files is refused too."""
    from datagen.shards.export import RECORD, export_extremerotation

    other = make_views_dir(tmp_path / "other", street(n=6, scenes=3), views_per_pano=6, seed=1)
    pair_dataset(other, max_translation=10, pairs_per_pano=6, cross_pairs_per_pano=4, test_pairs=12,
                 shard_size=10, workers=1, progress=False)
    dest = tmp_path / "er"
    export_extremerotation(other, dest)
    for split in ("train", "test"):  # killed before the end: the npy files are written last
        (dest / f"{split}_pair_rotation.npy").unlink()
    res = _export(paired, "--dest", dest)
    assert res.exit_code == 2 and f"holds part of an export of another dataset ({RECORD} differs)" in res.output
    s = export_extremerotation(paired, dest, overwrite=True)
    _same_as_views(paired, dest)
    # our own export, killed, and one image replaced by another of the same size: a resume rewrites it
    for split in ("train", "test"):
        (dest / f"{split}_pair_rotation.npy").unlink()
    jpgs = sorted(dest.glob("*/*.jpg"))
    stale = next(p for p in jpgs[1:] if p.stat().st_size <= jpgs[0].stat().st_size)
    stale.write_bytes(jpgs[0].read_bytes()[:stale.stat().st_size])
    again = export_extremerotation(paired, dest)
    assert again.kept == s.images - 1
    _same_as_views(paired, dest)
    # a folder this command did not write
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    res = _export(paired, "--dest", foreign)
    assert res.exit_code == 2 and f"holds files not written by an export of this dataset (no {RECORD})" in res.output


def _same_as_views(d, dest):
    """Every exported image is its view's bytes (read from the view shard with plain file reads)."""
    views = {v["view_id"]: v for v in pq.read_table(d / "views.parquet").to_pylist()}
    for split in ("train", "test"):
        for rec in np.load(dest / f"{split}_pair_rotation.npy", allow_pickle=True).item().values():
            for img in (rec["img1"], rec["img2"]):
                v = views[img["path"].split("/")[1][:-4]]
                with open(d / v["shard"], "rb") as f:
                    f.seek(v["offset"])
                    assert (dest / img["path"]).read_bytes() == f.read(v["size"]), img["path"]


@pytest.mark.parametrize("bad", ["../../escaped", "a/b", "..\\escaped"])
def test_export_refuses_ids_that_are_not_file_names(paired, tmp_path, bad):
    """A view id from a hand-edited views.parquet/pairs.parquet that would make a path outside
    --dest (or a sub-folder) is refused with one line before anything is written."""
    import pyarrow as pa

    from datagen.shards import manifest

    d = _copy(paired, tmp_path / "d")
    victim = pq.read_table(d / "pairs.parquet").column("view1")[0].as_py()
    for name, cols in (("views.parquet", ("view_id",)), ("pairs.parquet", ("view1", "view2"))):
        t = pq.read_table(d / name)
        for c in cols:
            t = t.set_column(t.schema.get_field_index(c), c,
                             pa.array([bad if v == victim else v for v in t.column(c).to_pylist()], pa.string()))
        if name == "views.parquet":
            manifest.write_table(d / name, t, kind="views")
        else:  # the parts rewritten and their new sha256s recorded, as a tool that edits them would
            rewrite_pairs(d, t)
    dest = tmp_path / "out" / "er"
    res = _export(d, "--dest", dest)
    assert res.exit_code == 2 and f"view id {bad + '.jpg'!r} cannot be a file name" in res.output, res.output
    assert not list((tmp_path / "out").rglob("*.jpg")) and not list(tmp_path.glob("escaped*"))
    assert not list(tmp_path.rglob("escaped.jpg"))


def test_export_file_url_and_unfinished_pair_stage(paired, tmp_path):
    res = _export(f"file://{paired}", "--dest", f"file://{tmp_path / 'er'}")
    assert res.exit_code == 0, res.output
    assert (tmp_path / "er" / "train_pair_rotation.npy").exists()
    d = _copy(paired, tmp_path / "d")
    doc = json.loads((d / "dataset.json").read_text())
    doc["pair"]["status"] = "writing"
    (d / "dataset.json").write_text(json.dumps(doc))
    res = _export(d, "--dest", tmp_path / "er2")
    assert res.exit_code == 2 and "the pair stage did not finish (status 'writing')" in res.output
    res = _export(d, "--dest", "s3://bucket/er")
    assert res.exit_code == 2 and "works on local folders" in res.output


def test_export_refuses_pairs_of_other_views(paired, tmp_path):
    """A pair row whose view crc32 is not views.parquet's (the views were re-rendered after pairing):
    its labels describe other pictures; refused with one line."""
    import pyarrow as pa

    d = _copy(paired, tmp_path / "d")
    t = pq.read_table(d / "pairs.parquet")
    crc = t.column("view2_crc32").to_pylist()
    crc[3] = (crc[3] + 1) % 2**32
    rewrite_pairs(d, t.set_column(t.schema.get_field_index("view2_crc32"), "view2_crc32", pa.array(crc, pa.int64())))
    res = _export(d, "--dest", tmp_path / "er")
    assert res.exit_code == 2 and "is not the one views.parquet holds (panorama or crc32 differs)" in res.output

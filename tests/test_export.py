"""`datagen export extremerotation`: loaded as the reference dataloader does, ground truth recomputed."""
from __future__ import annotations

import os

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from datagen import DatagenError
from datagen import geometry as geo
from datagen.cli import app
from datagen.pairs.stage import pair_dataset

from test_pair import make_views_dir, street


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

"""Pipeline presets: the shipped ones, the format's errors, and `datagen run`."""
from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from datagen import DatagenError
from datagen.cli import app
from datagen.pipelines.presets import load_preset, preset_names, run_preset
from conftest import sample_panorama_files

EMBEDDED = len(sample_panorama_files())  # the panoramas the package ships: the embedded default

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


def test_shipped_presets():
    assert {"indoor", "outdoor"} <= set(preset_names())
    indoor, outdoor = load_preset("indoor"), load_preset("outdoor")
    assert (indoor.render["pitch_min"], indoor.render["pitch_max"], indoor.pair["max_translation"]) == (-30, 30, 3)
    assert (outdoor.render["pitch_min"], outdoor.render["pitch_max"], outdoor.pair["max_translation"]) == (-45, 45, 10)
    assert load_preset(ROOT / "pipelines" / "outdoor.toml").render == outdoor.render


def test_shipped_camera_presets_hold_their_sources_numbers():
    """The anchors' numbers (pipelines/README.md cites the files): GeoCalib's openpano(-radial).yaml and
    create_dataset_from_pano.py; ExtremeRotationsInTheWild's BatchRandomAspectRatio and README."""
    geo = load_preset("geocalib-openpano").render
    assert (geo["views_per_pano"], geo["size"], geo["yaw"], geo["fov_axis"]) == (16, 640, "grid:0:360", "vertical")
    assert (geo["roll"], geo["pitch"], geo["fov"]) == ("uniform:-45:45", "uniform:-45:45", "uniform:20:105")
    rad = load_preset("geocalib-openpano-radial").render
    assert {k: v for k, v in rad.items() if k in geo} == geo
    assert (rad["lens"], rad["lens_params"], rad["fov_kind"], rad["lens_fit"]) == (
        "radial", ["k1_hat=normal:0:0.07:-0.3:0.3"], "focal", "shrink")
    assert 0.3 / 0.07 == pytest.approx(4.285714285714286)  # their truncnorm's a, b in sigmas
    d_fov, d_im = load_preset("wild-d-fov").render, load_preset("wild-d-im").render
    assert (d_fov["size"], d_fov["pitch_min"], d_fov["pitch_max"]) == (256, -30.0, 30.0)
    assert d_im["aspect"] == "choice:256/192,256/168,256/144,256/128" and d_im["portrait"] == 0.5
    assert d_im["fov_axis"] == "long" and d_im["fov"] == d_fov["fov"]
    for name in ("wild-d-fov", "wild-d-im", "geocalib-openpano", "geocalib-openpano-radial"):
        from datagen.views.inputs import check_params
        r = dict(load_preset(name).render)
        keep = {k: r.pop(k) for k in ("quality", "panos_per_shard")}
        check_params(seed=0, pitch_min=r.pop("pitch_min", -30.0), pitch_max=r.pop("pitch_max", 30.0), **keep, **r)


@pytest.mark.parametrize("text,needle", [
    ("[render]\nsize = 64\nsizee = 3\n", "unknown key 'sizee' in [render]"),
    ("[render]\nsize = 64\n[pair]\nmax_translaton = 3\n", "unknown key 'max_translaton' in [pair]"),
    ("[render]\nsize = 64\n[train]\nepochs = 1\n", "unknown key 'train'"),
    ("[pair]\nmax_translation = 3\n", "no [render] table"),
    ("[render\nsize = 64\n", "not valid TOML"),
    ("render = 3\n", "'render' must be a table"),
    ("[render]\nout = 'x'\n", "unknown key 'out' in [render]"),
])
def test_bad_presets_name_file_and_key(tmp_path, text, needle):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(DatagenError) as e:
        load_preset(p)
    assert needle in str(e.value) and str(p) in str(e.value)
    r = runner.invoke(app, ["run", str(p), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and r.output.startswith("error: ") and needle in r.output
    assert not (tmp_path / "o").exists()


def test_unknown_preset_name():
    with pytest.raises(DatagenError, match="no such preset"):
        load_preset("underwater")


def test_run_render_only_preset_with_overrides(tmp_path):
    p = tmp_path / "tiny.toml"
    p.write_text('description = "tiny"\n[render]\nviews_per_pano = 3\nsize = 32\npitch_min = -5\npitch_max = 5\n'
                 'seed = 1\nworkers = 1\n')
    out = tmp_path / "o"
    r = runner.invoke(app, ["run", str(p), "--out", str(out), "--seed", "7"])
    assert r.exit_code == 0, r.output
    render = json.loads((out / "dataset.json").read_text())["render"]
    assert render["params"]["seed"] == 7 and render["params"]["size"] == 32 and render["views"] == 3 * EMBEDDED
    pitch = pq.read_table(out / "views.parquet")["pitch_deg"].to_numpy()
    assert pitch.min() >= -5 and pitch.max() <= 5
    assert not (out / "pairs.parquet").exists()


def test_run_renders_then_pairs(tmp_path):
    p = tmp_path / "both.toml"
    p.write_text("[render]\nviews_per_pano = 6\nsize = 32\nworkers = 1\n"
                 "[pair]\nmax_translation = 3.0\npairs_per_pano = 5\ntest_pairs = 2\nshard_size = 10\n")
    s = run_preset(p, tmp_path / "o", progress=False)
    assert s.render.views == 6 * EMBEDDED and s.pair is not None
    pairs = pq.read_table(tmp_path / "o" / "pairs.parquet")
    assert pairs.num_rows > 0
    # the embedded samples have no positions: every pair is within one panorama
    assert pairs["pano1"].to_pylist() == pairs["pano2"].to_pylist()

import json

import numpy as np
import pytest
import torch

from datagen import DatagenError
from datagen.model.checkpoint import load_checkpoint
from datagen.train import lr_factor, train

torch.set_num_threads(2)


class TinyLoader:
    """Stands in for PairLoader: a fixed set of pairs, reshuffled per epoch from (seed, epoch),
    with the same set_epoch / len / state_dict / load_state_dict contract. `noise`: each batch's img1
    gets noise from torch's global RNG, as an augmentation would (so a resume must restore that RNG)."""

    def __init__(self, n=6, batch_size=2, size=64, seed=0, noise=False):
        g = np.random.default_rng(123)
        self.img1 = torch.from_numpy(g.standard_normal((n, 3, size, size)).astype(np.float32))
        self.img2 = torch.from_numpy(g.standard_normal((n, 3, size, size)).astype(np.float32))
        self.bins = torch.from_numpy(g.integers(0, 360, (n, 3)))
        self.n, self.bs, self.seed = n, batch_size, seed
        self.epoch, self.pos, self.noise = 0, 0, noise

    def set_epoch(self, e):
        self.epoch, self.pos = e, 0

    def __len__(self):
        return self.n // self.bs

    def state_dict(self):
        return {"epoch": self.epoch, "pos": self.pos}

    def load_state_dict(self, s):
        self.epoch, self.pos = s["epoch"], s["pos"]

    def __iter__(self):
        order = np.random.default_rng([self.seed, self.epoch]).permutation(self.n)
        while self.pos < len(self):
            idx = torch.from_numpy(order[self.pos * self.bs:(self.pos + 1) * self.bs])
            self.pos += 1
            img1 = self.img1[idx] + (0.5 * torch.randn(len(idx), *self.img1.shape[1:]) if self.noise else 0)
            yield {"img1": img1, "img2": self.img2[idx], "rel_yaw_bin": self.bins[idx, 0],
                   "pitch1_bin": self.bins[idx, 1], "pitch2_bin": self.bins[idx, 2],
                   "rotation": torch.eye(3).repeat(len(idx), 1, 1), "overlap": torch.zeros(len(idx), dtype=torch.int64),
                   "pair_id": [f"p{i}" for i in idx.tolist()]}


class FixedBatch(TinyLoader):
    def __iter__(self):
        idx = torch.arange(self.bs)
        for _ in range(6):
            yield {"img1": self.img1[idx], "img2": self.img2[idx], "rel_yaw_bin": self.bins[idx, 0],
                   "pitch1_bin": self.bins[idx, 1], "pitch2_bin": self.bins[idx, 2]}

    def __len__(self):
        return 6


def test_lr_schedule_holds_then_decays_linearly_to_min():
    total = 100
    f = [lr_factor(s, total, 5e-4, 5e-6) for s in range(total)]
    assert f[0] == f[50] == 1.0
    assert f[99] == pytest.approx(0.01)
    assert all(a >= b for a, b in zip(f, f[1:]))
    assert f[75] == pytest.approx(1 - (75 - 50) / 49 * 0.99)


def test_training_steps_reduce_loss_on_a_fixed_batch(tmp_path):
    summary = train(None, tmp_path / "run", loader=FixedBatch(batch_size=4), steps=6, image_size=64, log_every=1,
                    checkpoint_every=0, progress=True)  # the bar (datagen.progress) on stderr
    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == list(range(1, 7))
    assert lines[-1]["loss"] < 0.5 * lines[0]["loss"]
    assert {"loss_rel_yaw", "loss_pitch1", "loss_pitch2", "lr", "pairs_per_s"} <= set(lines[0])
    assert summary["steps"] == 6 and summary["device"] == "cpu"
    cfg = json.loads((tmp_path / "run" / "config.json").read_text())
    assert cfg["image_size"] == 64 and cfg["parameters"] == summary["parameters"]


@pytest.mark.parametrize("stop", [2, 3])
def test_resume_continues_exactly(tmp_path, stop):
    # 4 steps over 3-batch epochs straight, vs `stop` steps (mid-epoch 0, or at its very end: the
    # loader is spent and the epoch not yet counted), then resumed to 4.
    opts = dict(steps=4, image_size=64, log_every=1, checkpoint_every=0, seed=3)
    train(None, tmp_path / "a", loader=TinyLoader(noise=True), **opts)
    first = train(None, tmp_path / "b", loader=TinyLoader(noise=True), stop_after=stop, **opts)
    assert first["stopped_early"] and first["steps"] == stop
    ck = load_checkpoint(tmp_path / "b" / "checkpoint.pt")
    assert ck["step"] == stop and ck["epoch"] == 0 and ck["loader"] == {"epoch": 0, "pos": stop}
    with pytest.raises(DatagenError, match="holds a run"):
        train(None, tmp_path / "b", loader=TinyLoader(noise=True), **opts)
    # a process killed after the checkpoint had logged one more step: that line is dropped and redone
    with open(tmp_path / "b" / "metrics.jsonl", "a") as f:
        f.write(json.dumps({"step": stop + 1, "loss": -1.0}) + "\n")
    second = train(None, tmp_path / "b", loader=TinyLoader(noise=True), resume=True, **opts)
    assert second["steps"] == 4 and not second["stopped_early"]

    a, b = load_checkpoint(tmp_path / "a" / "checkpoint.pt"), load_checkpoint(tmp_path / "b" / "checkpoint.pt")
    for k, v in a["model"].items():
        torch.testing.assert_close(b["model"][k], v, rtol=0, atol=0, msg=k)
    assert a["scheduler"] == b["scheduler"]
    sa, sb = a["optimizer"]["state"], b["optimizer"]["state"]
    assert sa.keys() == sb.keys()
    for k in sa:
        torch.testing.assert_close(sb[k]["exp_avg_sq"], sa[k]["exp_avg_sq"], rtol=0, atol=0)
    assert a["loader"] == b["loader"] and a["epoch"] == b["epoch"] == 1
    assert torch.equal(a["rng"], b["rng"])
    la = (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()
    lb = (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()
    assert [(json.loads(x)["step"], json.loads(x)["loss"]) for x in la] == \
        [(json.loads(x)["step"], json.loads(x)["loss"]) for x in lb] == \
        [(s, json.loads(x)["loss"]) for s, x in enumerate(la, 1)]


def test_resume_without_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(DatagenError, match="no checkpoint"):
        train(None, tmp_path / "none", loader=TinyLoader(), resume=True, steps=1, image_size=64)


def test_cli_train_resume_and_eval_on_real_pair_shards(tmp_path):
    # render + pair a tiny dataset, train through the real PairLoader, resume, evaluate
    from typer.testing import CliRunner

    from datagen.cli import app
    from datagen.pairs.stage import pair_dataset
    from datagen.views.render import render_dataset

    data = tmp_path / "data"
    render_dataset(None, data, views_per_pano=8, size=64, workers=1, progress=False)
    pair_dataset(data, test_pairs=6, test_scenes="interior", workers=1, progress=False)
    run = tmp_path / "run"
    cli = CliRunner()
    args = ["train", str(data), "--out", str(run), "--steps", "3", "--batch-size", "4", "--image-size", "64",
            "--workers", "0", "--checkpoint-every", "0"]
    r = cli.invoke(app, args[:5] + ["2"] + args[6:])
    assert r.exit_code == 0, r.output
    assert "trained 2/2 steps" in r.output
    # resume with only the new step count: batch size, image size and workers come from the run
    r = cli.invoke(app, ["train", str(data), "--out", str(run), "--steps", "3", "--resume"])
    assert r.exit_code == 0, r.output
    from datagen.loader.pairloader import PairLoader
    nb = len(PairLoader(data, batch_size=4, image_size=64, num_workers=0))
    ck = load_checkpoint(run / "checkpoint.pt")
    # the resumed run went on from the loader's saved place (a fresh loader would stand at batch 1)
    assert ck["step"] == 3 and (ck["loader"]["epoch"], ck["loader"]["batches"]) == divmod(3, nb)
    r = cli.invoke(app, ["eval", str(run), str(data), "--workers", "0"])
    assert r.exit_code == 0, r.output
    table = json.loads((run / "eval.json").read_text())
    import pyarrow.parquet as pq
    n_test = pq.read_table(data / "pairs.parquet", columns=["split"]).column("split").to_pylist().count("test")
    assert n_test > 0 and table["n"] == n_test == table["rotation"]["all"]["n"]  # each test pair once
    assert "median" in r.output
    r = cli.invoke(app, ["train", str(tmp_path / "nowhere"), "--out", str(tmp_path / "r2"), "--steps", "1"])
    assert r.exit_code == 2 and "error:" in r.output



def test_demo_data_holds_out_the_fixed_scenes_and_tables_split_real_from_synth(tmp_path):
    # the demo's split rule and per-group tables on a tiny version of its data (no training)
    import pyarrow.parquet as pq

    from datagen.pairs.stage import pair_dataset
    from datagen.views.render import render_dataset
    from datagen.demo_train import demo_catalog, demo_test_scenes, split_tables
    from datagen.model.checkpoint import build_model

    catalog = demo_catalog(tmp_path / "panos", synth_scenes=2, synth_width=64, synth_seed=5)
    rows = catalog.read_text().splitlines()
    assert rows[0] == "pano_id,path,scene_id,heading_deg" and len(rows) == 1 + 3 + 2 * 2
    test = demo_test_scenes("interior", 2, 1, 5)
    assert test == ["interior", "synth_room_5_1", "synth_street_5_1"]
    data = tmp_path / "data"
    render_dataset(catalog, data, views_per_pano=6, size=64, workers=1, progress=False)
    pair_dataset(data, overlap_mix="large=1", test_pairs=12, test_scenes=test, workers=1, progress=False)
    t = pq.read_table(data / "pairs.parquet", columns=["split", "scene1", "pano1", "pano2"]).to_pydict()
    assert {s for s, sp in zip(t["scene1"], t["split"]) if sp == "test"} <= set(test)
    assert not {s for s, sp in zip(t["scene1"], t["split"]) if sp == "train"} & set(test)
    assert t["pano1"] == t["pano2"]  # same-panorama pairs only
    torch.manual_seed(0)
    tables = split_tables(build_model({"image_size": 64}), data, image_size=64, workers=0, baselines=True)
    n_real = sum(sp == "test" and s == "interior" for s, sp in zip(t["scene1"], t["split"]))
    n_synth = t["split"].count("test") - n_real
    assert n_real and n_synth
    assert tables["real"]["model"]["n"] == tables["real"]["constant"]["rotation"]["all"]["n"] == n_real
    assert tables["synth"]["model"]["rotation"]["all"]["n"] == n_synth


# --- checkpoints hold plain data only and are loaded without running code from the file ---

class RunsCode:
    """Unpickling this object calls open(path, "w"): a stand-in for os.system in a hostile file."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return open, (self.path, "w")


class Opaque:
    def __init__(self):
        self.position = 3


def hostile_checkpoint(path, payload):
    state = {"model": {}, "config": {"image_size": 64}, "step": 0, "loader": payload}
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(state, path)  # torch.save itself pickles anything: as someone else's tool would
    return path


def test_checkpoint_carrying_a_pickled_object_is_refused_without_running_it(tmp_path):
    marker = tmp_path / "code-ran"
    ck = hostile_checkpoint(tmp_path / "run" / "checkpoint.pt", RunsCode(marker))
    with pytest.raises(DatagenError) as e:
        load_checkpoint(ck)
    msg = str(e.value)
    assert str(ck) in msg and "refused" in msg and ".open)" in msg and "\n" not in msg
    with pytest.raises(DatagenError, match="refused"):
        train(None, tmp_path / "run", loader=TinyLoader(), resume=True, steps=1, image_size=64)
    assert not marker.exists()
    # an inert custom class is refused too, by name
    ck2 = hostile_checkpoint(tmp_path / "run2" / "checkpoint.pt", Opaque())
    with pytest.raises(DatagenError, match=r"refused.*Opaque"):
        load_checkpoint(ck2)
    # the payload is live: a full unpickle of the same file does run it
    torch.load(ck, weights_only=False)
    assert marker.exists()


def test_cli_eval_of_a_hostile_run_exits_2_with_one_line(tmp_path):
    from typer.testing import CliRunner

    from datagen.cli import app
    marker = tmp_path / "code-ran"
    hostile_checkpoint(tmp_path / "run" / "checkpoint.pt", RunsCode(marker))
    r = CliRunner().invoke(app, ["eval", str(tmp_path / "run"), str(tmp_path / "data"), "--workers", "0"])
    assert r.exit_code == 2, r.output
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and "checkpoint.pt" in lines[0], r.output
    assert not marker.exists()


def test_damaged_or_foreign_checkpoints_are_one_line_errors(tmp_path):
    from datagen.model.checkpoint import save_checkpoint
    good = tmp_path / "good.pt"
    save_checkpoint(good, {"model": {"w": torch.ones(2)}, "config": {"image_size": 64}, "step": 1})
    (tmp_path / "cut.pt").write_bytes(good.read_bytes()[:100])
    with pytest.raises(DatagenError, match="unreadable checkpoint") as e:
        load_checkpoint(tmp_path / "cut.pt")
    assert "\n" not in str(e.value) and "cut.pt" in str(e.value)
    torch.save({"weights": torch.ones(2)}, tmp_path / "other.pt")
    with pytest.raises(DatagenError, match="not a datagen checkpoint"):
        load_checkpoint(tmp_path / "other.pt")
    with pytest.raises(DatagenError, match="no checkpoint"):
        load_checkpoint(tmp_path / "absent.pt")


def test_saved_state_is_plain_data(tmp_path):
    from collections import OrderedDict

    from datagen.model.checkpoint import save_checkpoint
    state = {"model": OrderedDict(w=torch.arange(3.0)), "config": {"image_size": 64, "betas": (0.5, 0.9)},
             "step": np.int64(7), "loader": [{"epoch": np.int32(1), "seed": None, "ragged": "drop"}]}
    save_checkpoint(tmp_path / "c.pt", state)
    back = load_checkpoint(tmp_path / "c.pt")
    assert type(back["step"]) is int and back["step"] == 7 and type(back["loader"][0]["epoch"]) is int
    assert back["loader"] == [{"epoch": 1, "seed": None, "ragged": "drop"}] and back["config"]["betas"] == (0.5, 0.9)
    assert isinstance(back["model"], OrderedDict) and torch.equal(back["model"]["w"], torch.arange(3.0))
    # something a weights-only load would refuse is refused at save time, where it is, nothing written
    with pytest.raises(DatagenError, match=r"state\['loader'\]\[0\]\['plan'\] is a Opaque"):
        save_checkpoint(tmp_path / "d.pt", {**state, "loader": [{"plan": Opaque()}]})
    assert not (tmp_path / "d.pt").exists()


def test_seed_follows_the_one_seed_rule(tmp_path):
    from typer.testing import CliRunner

    from datagen.cli import app
    from datagen.demo_train import demo_train
    for bad in (-1, 2 ** 63, True, 1.5):
        with pytest.raises(DatagenError, match="seed"):
            train(None, tmp_path / "run", loader=TinyLoader(), steps=1, image_size=64, seed=bad)
        with pytest.raises(DatagenError, match="seed"):
            demo_train(tmp_path / "demo", seed=bad)
    assert not (tmp_path / "run").exists() and not (tmp_path / "demo").exists()
    for cmd in (["train", str(tmp_path / "data"), "--out", str(tmp_path / "r")], ["demo-train", "--out", str(tmp_path / "d")]):
        r = CliRunner().invoke(app, cmd + ["--seed", "-1"])
        assert r.exit_code == 2 and "seed" in r.output and len(r.output.strip().splitlines()) == 1, r.output

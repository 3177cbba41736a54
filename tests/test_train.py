import hashlib
import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from datagen import DatagenError
from datagen.model.checkpoint import load_checkpoint
from datagen.training.train import lr_factor, train

torch.set_num_threads(2)
# The reduced-width encoder for tests of plumbing (resume, CLI, options), not of learning: the
# same code paths at a fraction of the convolutions.
PLUMBING_WIDTH = 0.125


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
    # "half": the reference schedule laid out on 6 steps would decay from the third one.
    summary = train(None, tmp_path / "run", loader=FixedBatch(batch_size=4), steps=6, image_size=64, log_every=1,
                    checkpoint_every=0, progress=True, lr_schedule="half", width=PLUMBING_WIDTH)  # the bar (datagen.runtime.progress) on stderr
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
    opts = dict(steps=4, image_size=64, log_every=1, checkpoint_every=0, seed=3, width=PLUMBING_WIDTH)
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
            "--workers", "0", "--checkpoint-every", "0", "--width", str(PLUMBING_WIDTH)]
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
    assert json.loads((run / "config.json").read_text())["width"] == PLUMBING_WIDTH  # kept on resume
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
    from datagen.training.demo import demo_catalog, demo_test_scenes, split_tables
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
    from datagen.training.demo import demo_train
    for bad in (-1, 2 ** 63, True, 1.5):
        with pytest.raises(DatagenError, match="seed"):
            train(None, tmp_path / "run", loader=TinyLoader(), steps=1, image_size=64, seed=bad)
        with pytest.raises(DatagenError, match="seed"):
            demo_train(tmp_path / "demo", seed=bad)
    assert not (tmp_path / "run").exists() and not (tmp_path / "demo").exists()
    for cmd in (["train", str(tmp_path / "data"), "--out", str(tmp_path / "r")], ["demo-train", "--out", str(tmp_path / "d")]):
        r = CliRunner().invoke(app, cmd + ["--seed", "-1"])
        assert r.exit_code == 2 and "seed" in r.output and len(r.output.strip().splitlines()) == 1, r.output


# --- the reference's configurations (RuojinCai/ExtremeRotation_code), its own files: tests/data/reference ---
REFERENCE_DIR = Path(__file__).parent / "data" / "reference"
REFERENCE_CONFIGS = {"sun360": "configs/sun360/sun360_cv_distribution.yaml",
                     "interiornet": "configs/interiornet/interiornet_cv_distribution.yaml",
                     "streetlearn": "configs/streetlearn/streetlearn_cv_distribution.yaml"}
# Not in the configs: literals, read in the reference's source at commit 61edf0dc.
REF_FLOOR = 0.01  # trainers/utils/loss_utils.py:33  lr_l = 1.0 - min(1, ...) * (1 - 0.01)
REF_ENCODER_PASS = "separate"  # trainers/rotation_trainer.py:105-106  self.encoder(img1); self.encoder(img2)


def reference_config(name):
    """The reference's config of preset `name`, parsed, once its bytes match the sha256 that
    tests/data/reference/README.md records (so a copy edited by hand fails here, not quietly)."""
    import yaml
    rel = REFERENCE_CONFIGS[name]
    recorded = dict(re.findall(r"^\| (\S+) \| [0-9a-f]{40} \| ([0-9a-f]{64}) \|$",
                               (REFERENCE_DIR / "README.md").read_text(), re.M))
    data = (REFERENCE_DIR / rel).read_bytes()
    assert hashlib.sha256(data).hexdigest() == recorded[rel], f"{rel}: not the bytes README.md records"
    return yaml.safe_load(data)


def reference_values(name):
    """What the reference's trainer takes from config `name`, under recipes.py's option names."""
    cfg = reference_config(name)
    trainer, opt, models = cfg["trainer"], cfg["trainer"]["opt"], cfg["models"]
    assert opt["type"] == "adam"  # loss_utils.py:9 (the lr, betas and weight decay below are Adam's)
    zdims = {models[k]["zdim"] for k in ("rotationnet", "rotationnet_y", "rotationnet_z")}
    assert len(zdims) == 1, zdims
    lr = float(opt["lr"])  # loss_utils.py:10 float(cfgopt.lr): YAML 1.1 reads "5e-4" as a string
    return dict(
        epochs=trainer["epochs"], batch_size=cfg["data"]["train"]["batch_size"], image_size=cfg["data"]["height"],
        lr=lr, lr_min=REF_FLOOR * lr, beta1=opt["beta1"], beta2=opt["beta2"], weight_decay=opt["weight_decay"],
        lr_schedule={"linear": "reference"}[opt["scheduler"]], step_epoch=opt["step_epoch"], seed=trainer["seed"],
        skips=not models["encoder"]["not_concat"], feat_channels=models["encoder"]["num_out_layers"],
        zdim=zdims.pop(), encoder_pass=REF_ENCODER_PASS)


def reference_lambda(ep, step_size):
    """trainers/utils/loss_utils.py:32-34, retyped."""
    return 1.0 - min(1, max(0, ep - 0.5 * step_size) / float(0.45 * step_size)) * (1 - 0.01)


@pytest.mark.parametrize("name", sorted(REFERENCE_CONFIGS))
def test_each_preset_is_its_reference_configuration(name):
    from datagen.training.recipes import PRESETS
    want = reference_values(name)
    assert PRESETS[name] == want
    assert {k: type(v) for k, v in PRESETS[name].items()} == {k: type(v) for k, v in want.items()}


def test_reference_schedule_steps_like_the_reference_scheduler():
    """The oracle is the reference's own mechanism: a LambdaLR with its lambda, stepped with
    step(epoch=e) at the end of each epoch e (train.py:134 -> rotation_trainer.py:73)."""
    import warnings

    from datagen.training.train import reference_lr_factor
    ref = reference_values("sun360")
    lr, epochs, step_epoch = ref["lr"], ref["epochs"], ref["step_epoch"]
    per_epoch = 3
    opt = torch.optim.Adam([torch.zeros(1, requires_grad=True)], lr=lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda ep: reference_lambda(ep, step_epoch))
    expect = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # step(epoch) is deprecated in torch
        for epoch in range(epochs):
            expect += [opt.param_groups[0]["lr"]] * per_epoch
            sched.step(epoch=epoch)
    total = epochs * per_epoch
    got = [lr * reference_lr_factor(s, total, lr, ref["lr_min"], epochs, step_epoch) for s in range(total)]
    assert got == pytest.approx(expect, rel=1e-9)
    assert got[0] == got[7 * per_epoch - 1] == lr and got[11 * per_epoch] == pytest.approx(5e-6)


def test_train_uses_the_preset_betas_and_schedule(tmp_path):
    from datagen.training.train import reference_lr_factor
    train(None, tmp_path / "run", loader=FixedBatch(batch_size=2), steps=6, preset="sun360", image_size=64,
          log_every=1, checkpoint_every=0, width=PLUMBING_WIDTH)
    state = load_checkpoint(tmp_path / "run" / "checkpoint.pt", keys=("optimizer", "config"))
    group = state["optimizer"]["param_groups"][0]
    ref = reference_values("sun360")
    assert group["betas"] == (ref["beta1"], ref["beta2"]) and group["weight_decay"] == ref["weight_decay"]
    cfg = state["config"]
    assert cfg["preset"] == "sun360" and cfg["batch_size"] == ref["batch_size"] and cfg["image_size"] == 64
    lrs = [json.loads(x)["lr"] for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    # logged after step s (1-based): the lr of step s, laid out on 20 epochs of 6/20 steps
    assert lrs == pytest.approx([ref["lr"] * reference_lr_factor(s, 6, ref["lr"], ref["lr_min"], ref["epochs"],
                                                                 ref["step_epoch"]) for s in range(1, 7)])
    with pytest.raises(DatagenError, match="--preset 'sun361'"):
        train(None, tmp_path / "r2", loader=FixedBatch(), steps=1, preset="sun361", image_size=64)


def test_cli_preset_and_baseline_choices_are_one_line_errors(tmp_path):
    from typer.testing import CliRunner

    from datagen.cli import app
    r = CliRunner().invoke(app, ["train", str(tmp_path), "--out", str(tmp_path / "run"), "--preset", "sun36"])
    assert r.exit_code == 2 and "--preset 'sun36': expected one of sun360, interiornet, streetlearn" in r.output
    r = CliRunner().invoke(app, ["eval", str(tmp_path), str(tmp_path), "--baseline", "orb"])
    assert r.exit_code == 2 and "the only baseline is sift" in r.output


def test_resuming_a_run_saved_before_the_reference_options_keeps_its_old_settings(tmp_path):
    from datagen.model.checkpoint import save_checkpoint
    from datagen.training.train import LEGACY, RESUME_KEYS
    run = tmp_path / "run"
    train(None, run, loader=TinyLoader(), steps=2, image_size=64, stop_after=1, checkpoint_every=0, width=PLUMBING_WIDTH)
    state = load_checkpoint(run / "checkpoint.pt", keys=RESUME_KEYS)
    for k in LEGACY:
        del state["config"][k]
    save_checkpoint(run / "checkpoint.pt", state)
    train(None, run, loader=TinyLoader(), resume=True, checkpoint_every=0)
    cfg = json.loads((run / "config.json").read_text())
    assert (cfg["lr_schedule"], cfg["beta1"], cfg["beta2"], cfg["encoder_pass"]) == ("half", 0.5, 0.9, "joint")


ONE_STEP = dict(steps=2, image_size=64, log_every=1, checkpoint_every=0, seed=3, width=PLUMBING_WIDTH)


@pytest.fixture(scope="module")
def one_step_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "r"
    train(None, out, loader=TinyLoader(), stop_after=1, **ONE_STEP)
    return out


@pytest.mark.parametrize("edit,problem", [
    (lambda s: s.update(step="1"), "step '1' is not a count"),
    (lambda s: s.update(epoch=None), "epoch None is not a count"),
    (lambda s: s["config"].update(image_size="64"), "option image_size is '64', expected a int"),
    (lambda s: s["config"].update(lr=[5e-4]), r"option lr is \[0.0005\], expected a float"),
    (lambda s: s["config"].update(skips=1), "option skips is 1, expected a bool"),
    (lambda s: s.update(rng=[1, 2]), "rng is not a byte tensor"),
    (lambda s: s["optimizer"].update(param_groups=[]), "does not fit this run"),
])
def test_resume_from_a_checkpoint_with_wrong_types_is_one_line(one_step_run, tmp_path, edit, problem):
    """A hand-edited or foreign checkpoint.pt whose step, epoch, options or optimiser state are not
    what datagen writes: `train --resume` stops with one line, not a traceback from deep inside."""
    import shutil

    from datagen.model.checkpoint import save_checkpoint

    shutil.copytree(one_step_run, tmp_path / "r")
    path = tmp_path / "r" / "checkpoint.pt"
    state = load_checkpoint(path, keys=())
    edit(state)
    save_checkpoint(path, state)
    with pytest.raises(DatagenError, match=problem) as e:
        train(None, tmp_path / "r", loader=TinyLoader(), resume=True, **ONE_STEP)
    assert "\n" not in str(e.value) and "checkpoint.pt" in str(e.value)

"""The `datagen` command line: a thin layer over library functions.

Each command parses options, calls one function of the library and prints its summary; how it
ends when it cannot finish (one line, exit 2 for a user's error or a full disk, 128 + the signal
for Ctrl-C, SIGTERM, SIGHUP) is datagen.cli.exits.
"""
from __future__ import annotations

import sys
from enum import Enum
from pathlib import Path
from typing import Optional

import typer

from datagen import DatagenError
from datagen.cli.render import register_render
from datagen.cli.exits import user_errors as _user_errors

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Perspective crops of 360-degree panoramas, pairs and shards for relative-rotation learning.")


def main() -> None:  # pragma: no cover - entry point
    app()


# ---- render, run --------------------------------------------------------------


class OnError(str, Enum):
    fail = "fail"
    skip = "skip"


class Executor(str, Enum):
    local = "local"
    ray = "ray"


class Store(str, Enum):
    shards = "shards"
    index = "index"


# `datagen render` (its many view options live in datagen/cli/render.py)
register_render(app, _user_errors, OnError, Executor)


@app.command()
def run(
    preset: str = typer.Argument(..., help="indoor, outdoor, or a path to a preset .toml (see pipelines/)."),
    out: str = typer.Option(..., "--out", help="Output folder."),
    panoramas: Optional[Path] = typer.Option(None, "--panoramas", help="Panorama folder or catalog "
                                             "(overrides the preset; default: the embedded samples)."),
    seed: Optional[int] = typer.Option(None, "--seed", help="Seed for every stage (overrides the preset)."),
    workers: Optional[int] = typer.Option(None, "--workers", help="Processes (default: all cores)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace a different dataset already in --out."),
) -> None:
    """Run a pipeline preset: render, then pair if the preset has a pair table."""
    from datagen.pipelines.presets import run_preset
    with _user_errors():
        summary = run_preset(preset, out, panoramas=panoramas, seed=seed, workers=workers,
                             overwrite=overwrite, progress=sys.stderr.isatty())
    typer.echo(str(summary))


# ---- pair, synth, export, stats, preview ------------------------------------------
@app.command()
def pair(
    data_dir: str = typer.Argument(..., metavar="DIR", help="Folder (or URL) written by `datagen render`."),
    max_translation: Optional[float] = typer.Option(None, "--max-translation", help="Metres; also pair views "
                                                    "of two panoramas this close (needs positions)."),
    min_translation: Optional[float] = typer.Option(None, "--min-translation", help="Metres; cross pairs at "
                                                    "least this far apart."),
    pairs_per_pano: Optional[int] = typer.Option(None, "--pairs-per-pano", help="Same-panorama pairs per "
                                                 "panorama (default: 5 x its views, ~10 pairs per view; at "
                                                 "most its k(k-1)/2 distinct pairs, noted when fewer)."),
    cross_pairs_per_pano: Optional[int] = typer.Option(None, "--cross-pairs-per-pano", help="Cross pairs "
                                                       "each panorama takes part in, spread over its "
                                                       "neighbours (default: 10 x its views)."),
    overlap_mix: str = typer.Option("natural", "--overlap-mix", help="natural, balanced, or weights "
                                    "large=W,small=W,none=W (none=0 drops non-overlapping pairs); a "
                                    "weighted class with no candidate pair is an error; angle:W "
                                    "(e.g. angle:10, angle:1): a flat histogram of the rotation angle over W-degree "
                                    "bins where candidates allow."),
    overlap_by: str = typer.Option("angle", "--overlap-by", help="angle: the class by the rotation angle "
                                   "(< 45 large, <= 90 small, else none); fraction: by overlap12 and overlap21 "
                                   "and --overlap-thresholds (pinhole views only)."),
    overlap_thresholds: Optional[str] = typer.Option(None, "--overlap-thresholds", help="With --overlap-by "
                                                     "fraction: large=T,none=T (default large=0.5,none=0): "
                                                     "large if min(overlap12, overlap21) >= large, none if "
                                                     "max <= none, else small."),
    test_pairs: int = typer.Option(1000, "--test-pairs", help="Test pairs, drawn from held-out scenes only."),
    test_scenes: Optional[str] = typer.Option(None, "--test-scenes", help="Held-out scenes: a fraction in "
                                              "(0, 1) or a comma list of scene ids (default 0.1)."),
    shard_size: int = typer.Option(1000, "--shard-size", help="Pairs per shard (the last one may hold fewer)."),
    seed: int = typer.Option(0, "--seed", help="Fixes every choice; output does not depend on --workers."),
    workers: Optional[int] = typer.Option(None, "--workers", help="Processes (default: all cores)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace different pair data already in DIR."),
    executor: Executor = typer.Option(Executor.local, "--executor", help="local process pool or ray."),
    ray_address: Optional[str] = typer.Option(None, "--ray-address", help="Ray cluster address (with --executor ray)."),
    store: Store = typer.Option(Store.shards, "--store", help="shards: pair shards with copies of the JPEGs; "
                                "index: pairs.parquet only, each pair pointing at its views' bytes in the "
                                "view shards (PairLoader reads them by offset)."),
) -> None:
    """Pair the views of DIR within and across panoramas into pair shards and pairs.parquet."""
    with _user_errors():
        from datagen.pairs.stage import pair_dataset
        summary = pair_dataset(data_dir, max_translation=max_translation, min_translation=min_translation,
                               pairs_per_pano=pairs_per_pano, cross_pairs_per_pano=cross_pairs_per_pano,
                               overlap_mix=overlap_mix, overlap_by=overlap_by,
                               overlap_thresholds=overlap_thresholds, test_pairs=test_pairs, test_scenes=test_scenes,
                               shard_size=shard_size, seed=seed, workers=workers, overwrite=overwrite,
                               executor=executor.value, ray_address=ray_address, progress=sys.stderr.isatty(),
                               store=store.value)
    typer.echo(str(summary))


# synth
@app.command()
def synth(
    out: str = typer.Option(..., "--out", help="Folder for panoramas/*.jpg, catalog.csv and synth.json."),
    scene: str = typer.Option("street", "--scene", help="street or room."),
    n_panos: int = typer.Option(12, "--n-panos", help="Panoramas in all, 1 to 10000, split evenly over "
                                "the scenes."),
    n_scenes: int = typer.Option(2, "--n-scenes", help="Separate scenes (200 m apart; pairs split by "
                                 "scene), at most n-panos; at most 10 with --geodetic."),
    spacing: float = typer.Option(3.0, "--spacing", help="Metres between panoramas along the path "
                                  "(jittered), 0.1 to 100; at most 10 km of path per scene."),
    width: int = typer.Option(1024, "--width", help="Panorama width, even, 16 to 4096 (height = width / 2)."),
    seed: int = typer.Option(0, "--seed", help="Fixes the scenes, the path and the headings "
                             "(0 to 2**63 - 1)."),
    geodetic: bool = typer.Option(False, "--geodetic", help="Write lat, lon, alt_m instead of x_m, y_m, z_m."),
    origin: str = typer.Option(",".join(str(v) for v in (47.3769, 8.5417, 408.0)), "--origin",
                               help="LAT,LON,ALT of ENU (0, 0, 0) with --geodetic: lat in "
                               "[-90, 90], lon in [-180, 180], alt in [-11000, 100000] m."),
    supersample: int = typer.Option(1, "--supersample", help="Rays per pixel side, 1 to 8 (2 = 2x2, 4x "
                                    "the time); width x supersample at most 4096."),
    workers: Optional[int] = typer.Option(None, "--workers", help="Processes (default: all cores)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace a catalog already in --out."),
) -> None:
    """Render panoramas of a procedural textured world along a path; write a catalog with positions."""
    from datagen.runtime.executor import default_workers
    from datagen.sources.synth import synth_dataset
    with _user_errors():
        try:
            org = tuple(float(v) for v in origin.split(","))
            assert len(org) == 3
        except (ValueError, AssertionError):
            raise DatagenError(f"--origin {origin!r}: expected LAT,LON,ALT") from None
        summary = synth_dataset(out, kind=scene, n_panos=n_panos, spacing_m=spacing, width=width, seed=seed,
                                n_scenes=n_scenes, geodetic=geodetic, origin=org, supersample=supersample,
                                workers=default_workers() if workers is None else workers, overwrite=overwrite)
    typer.echo(str(summary))


export_app = typer.Typer(no_args_is_help=True, help="Write pairs in another project's dataset layout.")
app.add_typer(export_app, name="export")


@export_app.command("extremerotation")
def export_extremerotation_cmd(
    data_dir: str = typer.Argument(..., metavar="DIR", help="Folder with pairs.parquet (after `datagen pair`)."),
    dest: str = typer.Option(..., "--dest", help="Output folder: {train,test}_pair_rotation.npy, <pano_id>/*.jpg."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an export already in --dest."),
) -> None:
    """The layout of RuojinCai/ExtremeRotation_code (its dataloader reads it unchanged)."""
    from datagen.shards.export import export_extremerotation
    with _user_errors():
        summary = export_extremerotation(data_dir, dest, overwrite=overwrite)
    typer.echo(str(summary))


@export_app.command("extremerotation-wild")
def export_extremerotation_wild_cmd(
    data_dir: str = typer.Argument(..., metavar="DIR", help="Folder with pairs.parquet (after `datagen pair`)."),
    dest: str = typer.Option(..., "--dest", help="Output folder: {train,test}_pair_rotation.npy, <pano_id>/*.jpg."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an export already in --dest."),
) -> None:
    """The layout of TAU-VAILab/ExtremeRotationsInTheWild (its 90_fov and d_fov stages read it unchanged)."""
    from datagen.shards.export import export_extremerotation_wild
    with _user_errors():
        summary = export_extremerotation_wild(data_dir, dest, overwrite=overwrite)
    typer.echo(str(summary))


@export_app.command("calibration")
def export_calibration_cmd(
    data_dir: str = typer.Argument(..., metavar="DIR", help="Folder with views.parquet (after `datagen render`)."),
    dest: str = typer.Option(..., "--dest", help="Output folder: calibration.csv, <pano_id>/*.jpg."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an export already in --dest."),
) -> None:
    """A per-image calibration table (roll, pitch, fov, camera model and parameters, gravity) and the images."""
    from datagen.shards.export import export_calibration
    with _user_errors():
        summary = export_calibration(data_dir, dest, overwrite=overwrite)
    typer.echo(str(summary))


@app.command()
def stats(
    data_dir: str = typer.Argument(..., metavar="DIR", help="Folder with pairs.parquet."),
    png: Optional[str] = typer.Option(None, "--png", help="Histogram image (default DIR/stats.png)."),
    no_png: bool = typer.Option(False, "--no-png", help="Print the counts only."),
) -> None:
    """Pair counts per split, kind and overlap class; histograms of the labels as a PNG."""
    from datagen.pairs.stats import dataset_stats
    with _user_errors():
        summary = dataset_stats(data_dir, png=png, write_png=not no_png)
    typer.echo(str(summary))


@app.command()
def preview(
    data_dir: str = typer.Argument(..., metavar="DIR", help="Folder with pairs.parquet."),
    out: str = typer.Option("preview.png", "--out", help="PNG to write."),
    n: int = typer.Option(4, "--n", help="Pairs to show (same- and cross-panorama alternate)."),
    seed: int = typer.Option(0, "--seed", help="Which pairs are picked."),
    pair_id: Optional[list[str]] = typer.Option(None, "--pair-id", help="Show these pairs instead (repeatable)."),
) -> None:
    """Both crops of a few pairs beside their panorama(s), with the crop footprints outlined."""
    from datagen.pairs.preview import preview_pairs
    with _user_errors():
        path = preview_pairs(data_dir, out, n=n, seed=seed, pair_ids=pair_id)
    typer.echo(f"wrote {path}")

# ---- train, eval, baseline, demo-train -------------------------------------------
@app.command("train")
def train_cmd(
    data: str = typer.Argument(..., metavar="DATA", help="Folder with pairs.parquet + pair shards (or shard pattern)."),
    out: Path = typer.Option(..., "--out", help="Run folder: checkpoint.pt, config.json, metrics.jsonl."),
    epochs: Optional[int] = typer.Option(None, "--epochs", help="Epochs (default 20; --steps wins)."),
    steps: Optional[int] = typer.Option(None, "--steps", help="Optimiser steps in all."),
    batch_size: Optional[int] = typer.Option(None, "--batch-size", help="Pairs per batch, per GPU under "
                                             "torchrun (default 20; on --resume: the run's)."),
    lr: Optional[float] = typer.Option(None, "--lr", help="Adam learning rate (default 5e-4; decays to 1 % "
                                       "of it, see --lr-schedule)."),
    image_size: Optional[int] = typer.Option(None, "--image-size", help="Input side in pixels, a multiple of "
                                             "64 (default 128)."),
    workers: Optional[int] = typer.Option(None, "--workers", help="Loader worker processes (default 2)."),
    seed: Optional[int] = typer.Option(None, "--seed", help="Fixes initialisation and data order (default 0)."),
    resume: bool = typer.Option(False, "--resume", help="Continue from OUT/checkpoint.pt."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Start over in an OUT that holds a run."),
    checkpoint_every: Optional[int] = typer.Option(None, "--checkpoint-every", help="Steps between checkpoints "
                                                   "(default 500; also at each epoch end; 0: only at the end)."),
    device: Optional[str] = typer.Option(None, "--device", help="cpu, cuda, cuda:1 (default: CUDA if present)."),
    preset: Optional[str] = typer.Option(None, "--preset", help="A reference configuration's hyper-parameters: "
                                         "sun360, interiornet or streetlearn (options given override it)."),
    lr_schedule: Optional[str] = typer.Option(None, "--lr-schedule", help="reference (default: the reference's "
                                              "epoch-wise linear decay) or half (held half the steps, then linear)."),
    encoder_pass: Optional[str] = typer.Option(None, "--encoder-pass", help="separate (default, the reference: "
                                               "BatchNorm statistics per image set) or joint (one pass over both)."),
    width: Optional[float] = typer.Option(None, "--width", help="Encoder width multiplier in (0, 1] (default 1, "
                                          "the reference; 0.125 for CPU-sized runs)."),
) -> None:
    """Train the dense-correlation-volume rotation model (multi-GPU: torchrun --nproc-per-node N)."""
    import os

    from datagen.training.train import train
    with _user_errors(resume="rerun with --resume to continue from the last checkpoint"):
        s = train(data, out, epochs=epochs, steps=steps, batch_size=batch_size, lr=lr, image_size=image_size,
                  workers=workers, seed=seed, resume=resume, overwrite=overwrite,
                  checkpoint_every=checkpoint_every, device=device, progress=sys.stderr.isatty(),
                  preset=preset, lr_schedule=lr_schedule, encoder_pass=encoder_pass, width=width)
    if int(os.environ.get("RANK", 0)) == 0:
        typer.echo(f"trained {s['steps']}/{s['total_steps']} steps ({s['parameters']:,} parameters, {s['device']}, "
                   f"{s['amp']}) at {s['pairs_per_s']:.1f} pairs/s; last loss {s['loss']:.3f} -> {s['run']}")


@app.command("eval")
def eval_cmd(
    run: Path = typer.Argument(..., metavar="RUN", help="Run folder written by `datagen train`."),
    data: str = typer.Argument(..., metavar="DATA", help="Data folder (its test split is evaluated)."),
    split: str = typer.Option("test", "--split", help="Split to evaluate."),
    batch_size: int = typer.Option(50, "--batch-size", help="Pairs per batch."),
    workers: int = typer.Option(2, "--workers", help="Loader worker processes."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the table here (default RUN/eval.json)."),
    device: Optional[str] = typer.Option(None, "--device", help="cpu or cuda (default: CUDA if present)."),
    baseline: Optional[str] = typer.Option(None, "--baseline", help="Also run this baseline on the same pairs "
                                           "(sift) for --table / --plot."),
    table_out: Optional[Path] = typer.Option(None, "--table", help="Write model (and baseline) side by side: "
                                             "markdown here, JSON beside it (.json)."),
    plot: Optional[Path] = typer.Option(None, "--plot", help="Draw median error against the true angle (PNG)."),
) -> None:
    """Geodesic error per overlap class (mean, median, share <= 10 deg), top-2 and per-angle errors."""
    from rich.console import Console

    from datagen.training.evaluate import evaluate, plot_error_curves, render_table, write_comparison
    with _user_errors():
        if baseline not in (None, "sift"):
            raise DatagenError(f"--baseline {baseline!r}: the only baseline is sift")
        model_pairs: dict = {}
        t = evaluate(run, data, split=split, batch_size=batch_size, workers=workers, device=device,
                     json_path=json_out, per_pair=model_pairs)
        tables, curves = {"model": t}, {"model": model_pairs}
        if baseline == "sift":
            from datagen.training.baseline import sift_baseline
            sift_pairs: dict = {}
            tables["sift"] = sift_baseline(data, split=split, per_pair=sift_pairs)
            curves["sift"] = sift_pairs
        if table_out:
            write_comparison(tables, table_out)
        if plot:
            plot_error_curves(curves, plot)
    Console().print(render_table(t, title=f"{run} on {data} ({split}, {t['n']} pairs)"))
    if "sift" in tables:
        Console().print(render_table(tables["sift"], title=f"SIFT on {data} ({split}; successful pairs only)"))
    for p in (table_out, plot):
        if p:
            typer.echo(f"wrote {p}")


baseline_app = typer.Typer(no_args_is_help=True, help="Classical baselines, evaluated like the model.")
app.add_typer(baseline_app, name="baseline")


@baseline_app.command("sift")
def baseline_sift_cmd(
    data: str = typer.Argument(..., metavar="DATA", help="Data folder with pairs.parquet and pair shards."),
    split: str = typer.Option("test", "--split", help="Split to evaluate."),
    limit: Optional[int] = typer.Option(None, "--limit", help="At most this many pairs."),
    ratio: float = typer.Option(0.75, "--ratio", help="Lowe's ratio test threshold."),
    min_inliers: int = typer.Option(10, "--min-inliers", help="Fewer RANSAC inliers count as a failure."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Also write the table as JSON here."),
    table_out: Optional[Path] = typer.Option(None, "--table", help="Markdown table here, JSON beside it; with "
                                             "--run, the model side by side."),
    run: Optional[Path] = typer.Option(None, "--run", help="A run folder to evaluate on the same pairs for --table."),
) -> None:
    """SIFT + ratio test + RANSAC (rotation-only for same-panorama pairs, essential matrix otherwise)."""
    from rich.console import Console

    from datagen.training.baseline import sift_baseline
    from datagen.training.evaluate import GROUPS, evaluate, render_table, write_comparison
    with _user_errors():
        if run is not None and limit is not None:
            raise DatagenError("--run with --limit: the model would see other pairs than SIFT; drop --limit")
        t = sift_baseline(data, split=split, limit=limit, ratio=ratio, min_inliers=min_inliers, json_path=json_out)
        if table_out:
            tables = {"sift": t}
            if run is not None:
                tables = {"model": evaluate(run, data, split=split), **tables}
            write_comparison(tables, table_out)
    Console().print(render_table(t, title=f"SIFT on {data} ({split}; successful pairs only)"))
    typer.echo("success/failure: " + "  ".join(f"{g} {t['counts'][g]['success']}/{t['counts'][g]['failure']}"
                                               for g in GROUPS))


@app.command("demo-train")
def demo_train_cmd(
    out: Path = typer.Option(Path("demo-out-train"), "--out", help="Output folder (data/, run/, demo.json)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace what is already in --out."),
    steps: Optional[int] = typer.Option(None, "--steps", help="Training steps (default 300)."),
    image_size: Optional[int] = typer.Option(None, "--image-size", help="Input side (default 64)."),
    batch_size: Optional[int] = typer.Option(None, "--batch-size", help="Pairs per batch (default 8)."),
    seed: int = typer.Option(0, "--seed", help="Seed for data, initialisation and order."),
) -> None:
    """A CPU-sized training on data from the embedded default (real + procedural scenes): errors of
    constant, untrained and trained model on held-out scenes."""
    from datagen.training.demo import demo_lines, demo_train
    with _user_errors():
        r = demo_train(out, overwrite=overwrite, seed=seed, steps=steps, image_size=image_size,
                       batch_size=batch_size, progress=sys.stderr.isatty())
    typer.echo(f"test pairs from held-out scene(s) {r['options']['test_scenes']}; "
               f"rotation error in degrees (trained {r['train']['steps']} steps in {r['train_s']:.0f} s):")
    for line in demo_lines(r):
        typer.echo("  " + line)
    typer.echo(f"-> {out / 'demo.json'}")


# ---- verify ----------------------------------------------------------------
@app.command("verify")
def verify_cmd(
    data_dir: str = typer.Argument(..., metavar="DIR", help="dataset folder or URL (s3://bucket/prefix, ...)"),
    deep: bool = typer.Option(False, "--deep", help="also decode every image"),
) -> None:
    """Check every shard against the manifests and recorded checksums; exit 1 when anything is wrong."""
    from datagen.shards.verify import verify_dataset
    with _user_errors():
        report = verify_dataset(data_dir, deep=deep)
    typer.echo(str(report))
    if not report.ok:
        raise typer.Exit(1)

# ---- demo -------------------------------------------------------------------------------------

@app.command()
def demo(
    out: Path = typer.Option(Path("demo-out"), "--out", help="Output folder."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace what is already in --out."),
    workers: Optional[int] = typer.Option(None, "--workers", help="Processes (default: all cores)."),
) -> None:
    """The pipeline on embedded data (no download): the sample panoramas and a procedural street world."""
    from datagen.pipelines.demo import run_demo
    with _user_errors():
        summary = run_demo(out, workers=workers, overwrite=overwrite, progress=sys.stderr.isatty())
    typer.echo(str(summary))

"""`datagen render` on the command line: its options (the per-view cameras make them many), registered
on the app by datagen/cli/app.py, which passes its error handling and option enums in. (No postponed
annotations here: typer reads them, and the enums are this function's arguments.)"""

import sys
from typing import Optional

import typer

_DIST = "a number or uniform:a:b, normal:mu:sigma[:lo:hi], choice:v1,v2,...[:w1,...], grid:a:b."


def register_render(app: typer.Typer, user_errors, OnError, Executor) -> None:  # noqa: N803 (enum classes)
    """Add the `render` command to `app`; `user_errors` turns DatagenError into one line and exit 2."""
    _user_errors = user_errors

    @app.command()
    def render(
        out: str = typer.Option(..., "--out", help="Output folder or URL (s3://bucket/prefix): views/, views.parquet, dataset.json."),
        panoramas: Optional[str] = typer.Option(None, "--panoramas", help="Folder (or URL) of panoramas (jpg/png) or a "
                                                 "catalog .csv/.parquet; default: the embedded samples."),
        views_per_pano: int = typer.Option(100, "--views-per-pano", help="Views cut from each panorama."),
        size: int = typer.Option(256, "--size", help="Crop side in pixels (the long side with --aspect)."),
        fov: str = typer.Option("90", "--fov", help=f"Field of view across --fov-axis, degrees; {_DIST}"),
        fov_axis: str = typer.Option("horizontal", "--fov-axis", help="The side the fov spans: horizontal, vertical, long."),
        fov_kind: str = typer.Option("image", "--fov-kind", help="image: as the lens shows it; focal: the pinhole's f."),
        pitch_min: float = typer.Option(-30.0, "--pitch-min", help="Lowest pitch, degrees (>= -90)."),
        pitch_max: float = typer.Option(30.0, "--pitch-max", help="Highest pitch, degrees (<= 90)."),
        pitch: Optional[str] = typer.Option(None, "--pitch", help=f"Pitch instead of --pitch-min/max; {_DIST}"),
        yaw: Optional[str] = typer.Option(None, "--yaw", help=f"Yaw (default uniform:-180:180); {_DIST}"),
        roll: str = typer.Option("0", "--roll", help=f"Roll, degrees, + turns the content clockwise; {_DIST}"),
        aspect: str = typer.Option("1", "--aspect", help=f"Long side / short side (--size is the long side); {_DIST}"),
        portrait: float = typer.Option(0.0, "--portrait", help="Share of views taller than wide, in [0, 1]."),
        lens: str = typer.Option("pinhole", "--lens", help="pinhole, radial (k1 k2), division (k1), kb (k1-k4), ucm (xi)."),
        lens_param: Optional[list[str]] = typer.Option(None, "--lens-param", help="NAME=DISTRIBUTION, repeated."),
        lens_fit: str = typer.Option("fill", "--lens-fit", help="fill: black outside the lens's field; shrink: narrow."),
        seed: int = typer.Option(0, "--seed", help="Fixes every view; output does not depend on --workers."),
        workers: Optional[int] = typer.Option(None, "--workers", help="Processes (default: all cores)."),
        quality: int = typer.Option(95, "--quality", help="JPEG quality, 1-100."),
        on_error: OnError = typer.Option(OnError.fail, "--on-error", help="fail: stop at a bad panorama; "
                                         "skip: render the rest and list it in dataset.json."),
        panos_per_shard: int = typer.Option(10, "--panos-per-shard", help="Panoramas per shard (one work unit)."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace a different dataset already in --out."),
        executor: Executor = typer.Option(Executor.local, "--executor", help="local process pool or ray."),
        ray_address: Optional[str] = typer.Option(None, "--ray-address", help="Ray cluster address (with --executor ray)."),
        allow_small: bool = typer.Option(False, "--allow-small", help="Render panoramas under a quarter of the width "
                                         "the crops need (refused by default)."),
    ) -> None:
        """Cut perspective views from panoramas into WebDataset shards with a Parquet manifest."""
        with _user_errors():
            from datagen.views.render import render_dataset
            summary = render_dataset(panoramas, out, views_per_pano=views_per_pano, size=size, fov=fov, fov_axis=fov_axis,
                                     fov_kind=fov_kind, yaw=yaw, pitch=pitch, roll=roll, aspect=aspect, portrait=portrait,
                                     lens=lens, lens_params=lens_param, lens_fit=lens_fit,
                                     pitch_min=pitch_min, pitch_max=pitch_max, seed=seed, workers=workers,
                                     quality=quality, on_error=on_error.value, panos_per_shard=panos_per_shard,
                                     overwrite=overwrite, executor=executor.value, ray_address=ray_address,
                                     progress=sys.stderr.isatty(), allow_small=allow_small)
        typer.echo(str(summary))

"""`datagen demo`: the whole data pipeline on the embedded data, with no download.

1. the indoor preset on the shipped sample panoramas (pairs within each panorama);
2. the procedural street world (`datagen synth`), then the outdoor preset on it, which adds
   cross-panorama pairs under 10 m; 3. stats (counts and histogram PNGs) of both.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass
class DemoSummary:
    out: Path
    samples: object
    world: object
    street: object
    samples_stats: object
    street_stats: object

    def __str__(self) -> str:
        return "\n".join([
            f"== embedded sample panoramas -> {self.out / 'samples'}", str(self.samples), str(self.samples_stats),
            f"== procedural street world -> {self.out / 'world'}", str(self.world),
            f"== outdoor preset on the world -> {self.out / 'street'}", str(self.street), str(self.street_stats),
        ])


def run_demo(out: str | Path = "demo-out", *, workers: int | None = None, overwrite: bool = False,
             progress: bool = True) -> DemoSummary:
    from datagen.pipelines.presets import run_preset
    from datagen.pairs.stats import dataset_stats
    from datagen.runtime.executor import default_workers
    from datagen.sources.synth import synth_dataset

    out = Path(out)
    samples = run_preset("indoor", out / "samples", workers=workers, overwrite=overwrite, progress=progress)
    world = synth_dataset(out / "world", kind="street", n_panos=12, workers=workers or default_workers(), overwrite=overwrite)
    street = run_preset("outdoor", out / "street", panoramas=out / "world" / "catalog.csv", workers=workers,
                        overwrite=overwrite, progress=progress)
    return DemoSummary(out, samples, world, street, dataset_stats(out / "samples"), dataset_stats(out / "street"))

"""Pipeline presets: small TOML files that `datagen run PRESET` executes (render, then pair).

A preset has a `[render]` table and optionally a `[pair]` table; their keys are the keyword names of
`datagen.views.render.render_dataset` and `datagen.pairs.pair_dataset`. An optional top-level
`description` string says what the preset is for. Anything else is an error naming the file and key.
"""
from __future__ import annotations

import inspect
import tomllib
from dataclasses import dataclass
from pathlib import Path

from datagen import DatagenError
from datagen.pairs.stage import pair_dataset
from datagen.shards import manifest
from datagen.views.render import render_dataset

# Presets ship beside the package in a source checkout (`pipelines/`).
PRESET_DIR = Path(__file__).resolve().parents[2] / "pipelines"
_NOT_IN_PRESETS = {"out", "data_dir", "progress", "overwrite"}  # per-run choices, given on the command line


@dataclass
class Preset:
    path: Path
    description: str
    render: dict
    pair: dict | None


@dataclass
class RunSummary:
    render: object
    pair: object | None

    def __str__(self) -> str:
        return "\n".join(str(s) for s in (self.render, self.pair) if s is not None)


def _render_keys() -> set[str]:
    return set(inspect.signature(render_dataset).parameters) - _NOT_IN_PRESETS


def _pair_keys() -> set[str]:
    params = inspect.signature(pair_dataset).parameters
    return {k for k, p in params.items() if p.kind is inspect.Parameter.KEYWORD_ONLY} - _NOT_IN_PRESETS


def preset_names() -> list[str]:
    return sorted(p.stem for p in PRESET_DIR.glob("*.toml")) if PRESET_DIR.is_dir() else []


def preset_path(name: str | Path) -> Path:
    """A preset name (`indoor`, `outdoor`: pipelines/NAME.toml) or a path to a .toml file."""
    p = Path(name).expanduser()
    if p.suffix == ".toml" or p.parent != Path(".") or p.exists():
        if not p.is_file():
            raise DatagenError(f"{p}: preset file does not exist")
        return p.resolve()
    cand = PRESET_DIR / f"{name}.toml"
    if not cand.is_file():
        known = ", ".join(preset_names()) or "none found"
        raise DatagenError(f"preset {str(name)!r}: no such preset in {PRESET_DIR} (known: {known}) "
                           f"and no such file")
    return cand


def load_preset(name: str | Path) -> Preset:
    path = preset_path(name)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise DatagenError(f"{path}: cannot read: {e.strerror or e}") from e
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise DatagenError(f"{path}: not valid TOML: {e}") from e
    for key, value in doc.items():
        if key == "description":
            if not isinstance(value, str):
                raise DatagenError(f"{path}: description must be a string")
        elif key not in ("render", "pair"):
            raise DatagenError(f"{path}: unknown key {key!r} (a preset has [render], [pair] and description)")
        elif not isinstance(value, dict):
            raise DatagenError(f"{path}: {key!r} must be a table ([{key}])")
    if "render" not in doc:
        raise DatagenError(f"{path}: no [render] table")
    render = dict(doc["render"])
    pair = dict(doc["pair"]) if "pair" in doc else None
    for table, allowed in (("render", _render_keys()), ("pair", _pair_keys())):
        for key, value in (doc.get(table) or {}).items():
            if key not in allowed:
                raise DatagenError(f"{path}: unknown key {key!r} in [{table}] "
                                   f"(known: {', '.join(sorted(allowed))})")
            if isinstance(value, dict):
                raise DatagenError(f"{path}: [{table}] {key} must be a value, not a table")
    if isinstance(render.get("panoramas"), str):  # relative to the preset file, like catalog paths
        render["panoramas"] = str((path.parent / render["panoramas"]).resolve())
    return Preset(path, doc.get("description", ""), render, pair)


def run_preset(preset: str | Path | Preset, out: str | Path, *, panoramas: str | Path | None = None,
               seed: int | None = None, workers: int | None = None, overwrite: bool = False,
               progress: bool = True) -> RunSummary:
    """Render with the preset's [render] options, then pair with [pair] if it has one.

    Command-line values (panoramas, seed, workers) override the preset's.
    """
    p = preset if isinstance(preset, Preset) else load_preset(preset)
    render_kw = dict(p.render)
    if panoramas is not None:
        render_kw["panoramas"] = panoramas
    if seed is not None:
        render_kw["seed"] = seed
    if workers is not None:
        render_kw["workers"] = workers
    pano = render_kw.pop("panoramas", None)
    rsum = render_dataset(pano, out, overwrite=overwrite, progress=progress, **render_kw)
    psum = None
    if p.pair is not None:
        pair_kw = dict(p.pair)
        if seed is not None:
            pair_kw["seed"] = seed
        elif "seed" not in pair_kw and "seed" in render_kw:
            pair_kw["seed"] = render_kw["seed"]
        if workers is not None:
            pair_kw["workers"] = workers
        if not _has_positions(out):
            # a catalog without positions has no cross-panorama pairs: the translation limits do not apply
            for k in _CROSS_KEYS:
                pair_kw.pop(k, None)
        psum = pair_dataset(out, overwrite=overwrite, progress=progress, **pair_kw)
    return RunSummary(rsum, psum)


_CROSS_KEYS = ("max_translation", "min_translation", "cross_pairs_per_pano")


def _has_positions(out: str | Path) -> bool:
    doc = manifest.read_dataset(out, required="render")
    return bool(doc["render"].get("catalog", {}).get("positions"))

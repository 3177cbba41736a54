"""`datagen render`: perspective views of every panorama, as WebDataset shards and a Parquet manifest.

Work is split into fixed units of `panos_per_shard` panoramas (catalog order); a unit decodes each
of its panoramas once, cuts all its views, and writes one shard `views/views-{i:06d}.tar` and one
manifest part `parts/views-{i:06d}.parquet` (the part is written last: it marks the unit done).
Each panorama's views come from its own generator seeded by (seed, pano_id), so the bytes never
depend on the worker count or the order units finish in. A final merge writes `views.parquet`,
`panoramas.parquet` and `dataset.json`.

Before anything is written every panorama's header is checked (type, 2:1, size limits), so a bad
file fails the run up front, naming it. Each unit records the sha256 of every panorama it read; a
rerun resumes a finished unit only if its panoramas' contents are unchanged, and refuses a changed
one (its old views, and pairs built on them, would be kept) unless --overwrite.
"""
from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow as pa

from datagen import FORMAT_VERSION, DatagenError, __version__
from datagen.shards import manifest
from datagen.shards.layout import (DATASET_JSON, PAIRS_DIR, PANORAMA_SCHEMA, PANORAMAS_PARQUET, PARTS_DIR,
                                   VIEW_SCHEMA, VIEWS_DIR, VIEWS_PARQUET)
from datagen.sources.catalog import Catalog, Panorama, load_catalog
from datagen.sources.panorama import content_sha256, read_file
from datagen.views.inputs import check_headers, check_out_outside_panoramas, check_params, map_io
from datagen.views.samples import render_panorama, views_table
from datagen.runtime.executor import check_executor, check_workers, default_workers, map_units
from datagen.shards.pairs import remove_pairs_table
from datagen.shards.tar import sha256_file, shard_name, write_shard
from datagen import storage
from datagen.runtime import locks
from datagen.runtime.progress import Bar
from datagen.storage import listdir, makedirs, remove, remove_temporaries

UNIT_KEY = "datagen_unit"
# Parameters that define the bytes written (workers, executor and progress never do).
DATA_PARAMS = ("views_per_pano", "size", "fov", "pitch_min", "pitch_max", "seed", "quality", "panos_per_shard",
               "yaw", "pitch", "roll", "fov_axis", "fov_kind", "aspect", "portrait", "lens", "lens_params", "lens_fit")



# --- work units ---

@dataclass
class Unit:
    index: int
    out: str
    panoramas: list[Panorama]
    params: dict
    fingerprint: str
    on_error: str = "fail"
    single_thread: bool = False
    dataset: str = "{}"  # JSON of the dataset parameters, stamped into the part
    allow_small: bool = False
    rejected: dict = field(default_factory=dict)  # pano_id -> why its header was refused (--on-error skip)


@dataclass
class UnitResult:
    index: int
    shard: str | None          # relative to DIR; None when every panorama was skipped
    count: int
    size: int
    sha256: str | None
    panoramas: int
    skipped: list[dict] = field(default_factory=list)
    pano_sha256: dict = field(default_factory=dict)  # pano_id -> sha256 of the file as read (None: unreadable)
    allow_small: bool = False
    resumed: bool = False

    def info(self) -> dict:
        return {"index": self.index, "shard": self.shard, "count": self.count, "size": self.size,
                "sha256": self.sha256, "panoramas": self.panoramas, "skipped": self.skipped,
                "pano_sha256": self.pano_sha256, "allow_small": self.allow_small}


def _part_path(out: str, index: int) -> Path:
    return storage.path(out, PARTS_DIR, f"views-{index:06d}.parquet")


def _shard_rel(index: int) -> str:
    return f"{VIEWS_DIR}/{shard_name('views', index)}"


def _file_size(path: str) -> int | None:
    try:
        return storage.size(path)  # local or a URL
    except DatagenError:
        return None


def _unit_fingerprint(params: dict, panos: list[Panorama]) -> str:
    """The unit's parameters and catalog rows; the panoramas' contents are compared one by one."""
    doc = {"params": params, "format_version": FORMAT_VERSION, "datagen_version": __version__,
           "panoramas": [p.record() for p in panos]}
    return hashlib.sha256(manifest.json_bytes(doc)).hexdigest()


def render_unit(unit: Unit) -> UnitResult:
    """Render one unit and write its shard and manifest part (top level: runs in worker processes)."""
    if unit.single_thread:
        import cv2
        cv2.setNumThreads(1)  # one process per core already
    samples, columns, skipped, hashes = [], [], [], {}
    for p in unit.panoramas:
        hashes[p.pano_id] = None
        try:
            data = read_file(p.path)
            hashes[p.pano_id] = content_sha256(data)  # of the very bytes decoded
            if p.pano_id in unit.rejected:
                raise DatagenError(unit.rejected[p.pano_id])
            s, c = render_panorama(p, data, unit.params, unit.allow_small)
        except DatagenError as e:
            if unit.on_error != "skip":
                raise
            skipped.append({"pano_id": p.pano_id, "path": p.path, "reason": unit.rejected.get(p.pano_id, str(e))})
            continue
        samples += s
        columns.append(c)
    rel, info, places = None, None, []
    if samples:
        rel = _shard_rel(unit.index)
        info = write_shard(storage.path(unit.out, rel), samples)
        places = [(m.offset, m.size) for m in (info.members[key]["jpg"] for key, _ in samples)]
    result = UnitResult(unit.index, rel, len(samples), info.size if info else 0, info.sha256 if info else None,
                        len(columns), skipped, hashes, unit.allow_small)
    table = views_table(columns, rel, places)
    manifest.write_table(_part_path(unit.out, unit.index), table, kind="views",
                         extra={UNIT_KEY: json.dumps({"fingerprint": unit.fingerprint, **result.info()}),
                                "datagen_dataset": unit.dataset})
    return result


def _current_sha256(path: str) -> str | None:
    try:
        return content_sha256(read_file(path))
    except DatagenError:
        return None


def _completed(unit: Unit) -> UnitResult | None:
    """The result of a unit an earlier run finished with the same inputs, or None; DatagenError when
    one of its panoramas' contents changed since."""
    part = _part_path(unit.out, unit.index)
    meta = manifest.table_metadata(part)
    try:
        info = json.loads(meta[UNIT_KEY])
    except (KeyError, ValueError):
        return None
    if (meta.get(manifest.VERSION_KEY.decode()) != str(FORMAT_VERSION)
            or info.get("fingerprint") != unit.fingerprint or not isinstance(info.get("pano_sha256"), dict)):
        return None
    paths = [p.path for p in unit.panoramas]
    for p, now in zip(unit.panoramas, map_io(_current_sha256, paths, paths)):
        if now != info["pano_sha256"].get(p.pano_id):
            raise DatagenError(f"{p.path}: panorama changed since the last run into {unit.out} (its views "
                               f"are in {part}); use --overwrite to render again, or another --out")
    if info["skipped"] and (unit.on_error != "skip" or unit.allow_small != info.get("allow_small")):
        return None  # rerun it so that the bad panorama fails, or is rendered, as asked
    if info["shard"] is not None:
        shard = storage.path(unit.out, info["shard"])
        if _file_size(str(shard)) != info["size"] or sha256_file(shard) != info["sha256"]:
            return None
    return UnitResult(unit.index, info["shard"], info["count"], info["size"], info["sha256"],
                      info["panoramas"], info["skipped"], info["pano_sha256"], bool(info.get("allow_small")),
                      resumed=True)


# --- the stage ---

@dataclass
class RenderSummary:
    out: str
    views: int
    shards: int
    panoramas: int
    skipped: list[dict]
    seconds: float
    rendered_units: int
    resumed_units: int
    rendered_views: int

    @property
    def views_per_s(self) -> float:
        return self.rendered_views / self.seconds if self.seconds > 0 else 0.0

    def __str__(self) -> str:
        if not self.resumed_units:
            lines = [f"rendered {self.views} views of {self.panoramas} panoramas into {self.shards} shard(s) "
                     f"in {self.seconds:.1f} s ({self.views_per_s:.0f} views/s) -> {self.out}"]
        else:
            lines = [f"{self.views} views of {self.panoramas} panoramas in {self.shards} shard(s) -> {self.out}",
                     f"resumed: {self.resumed_units} of {self.resumed_units + self.rendered_units} unit(s) were "
                     f"already complete; rendered {self.rendered_views} views in {self.seconds:.1f} s"]
        if self.skipped:
            lines.append(f"skipped {len(self.skipped)} panorama(s):")
            lines += [f"  {s['path']}: {s['reason']}" for s in self.skipped]
        return "\n".join(lines)


def _existing_params(out: Path) -> tuple[str, dict] | None:
    """(where, recorded dataset params) of data already in `out`, if any."""
    doc = manifest.read_dataset(out)
    if isinstance(doc.get("render"), dict):
        r = doc["render"]
        recorded = {k: v for k, v in r.get("params", {}).items() if k in DATA_PARAMS}
        return str(manifest.dataset_path(out)), {**recorded, "catalog_sha256": r.get("catalog", {}).get("sha256")}
    for name in listdir(out / PARTS_DIR):
        if name.startswith("views-") and name.endswith(".parquet"):
            meta = manifest.table_metadata(out / PARTS_DIR / name)
            try:
                return str(out / PARTS_DIR / name), json.loads(meta["datagen_dataset"])
            except (KeyError, ValueError):
                continue
    return None


def _clear(out: Path) -> None:
    """Remove a previous render's outputs (overwrite); pairs built on them are stale too."""
    for sub, prefix, suffix in ((VIEWS_DIR, "views-", ".tar"), (PARTS_DIR, "views-", ".parquet")):
        for name in listdir(out / sub):
            if name.startswith(prefix) and (name.endswith(suffix) or ".tmp-" in name):
                remove(out / sub / name)
    for name in (VIEWS_PARQUET, PANORAMAS_PARQUET, DATASET_JSON):
        remove(out / name)
    for name in listdir(out / PAIRS_DIR):
        if name.endswith(".tar") or ".tmp-" in name:
            remove(out / PAIRS_DIR / name)
    remove_pairs_table(out)


@locks.locks_output("out", command="render", option="--out")
def render_dataset(panoramas: str | Path | None, out: str | Path, *, views_per_pano=100, size=256, fov=90.0,
                   pitch_min=-30.0, pitch_max=30.0, seed=0, workers=None, quality=95, on_error="fail",
                   panos_per_shard=10, overwrite=False, executor="local", ray_address=None,
                   progress=True, allow_small=False, yaw=None, pitch=None, roll=0.0, fov_axis="horizontal",
                   fov_kind="image", aspect=1.0, portrait=0.0, lens="pinhole", lens_params=None,
                   lens_fit="fill") -> RenderSummary:
    """Render `views_per_pano` views of every panorama into DIR (see the module docstring).

    Per-view cameras (docs/renderer.md; each a number or a distribution, `datagen.views.distributions`):
    fov (degrees across fov_axis: horizontal, vertical or long; fov_kind image or focal), yaw (default:
    uniform on [-180, 180)), pitch (default: uniform on [pitch_min, pitch_max]), roll, aspect (long side
    / short side, size is the long side), portrait (share of views taller than wide), lens (pinhole,
    radial, division, kb, ucm) with lens_params ({name: distribution} or ["name=distribution", ...])
    and lens_fit (fill: pixels outside the lens's valid field are black; shrink: narrow the view).
    allow_small: render panoramas under a quarter of needed_width(size, fov) too (refused by default).
    """
    t0 = time.perf_counter()
    if panoramas is not None:
        storage.check_output_path(panoramas, "--panoramas")
    params = check_params(views_per_pano=views_per_pano, size=size, fov=fov, pitch_min=pitch_min,
                          pitch_max=pitch_max, seed=seed, quality=quality, panos_per_shard=panos_per_shard,
                          yaw=yaw, pitch=pitch, roll=roll, fov_axis=fov_axis, fov_kind=fov_kind, aspect=aspect,
                          portrait=portrait, lens=lens, lens_params=lens_params, lens_fit=lens_fit)
    if on_error not in ("fail", "skip"):
        raise DatagenError(f"on-error {on_error!r}: use 'fail' or 'skip'")
    workers = default_workers() if workers is None else check_workers(workers)
    check_executor(executor, ray_address)
    catalog = load_catalog(panoramas)
    out = storage.path(out) if storage.is_url(out) else Path(out).expanduser().resolve()
    if out.exists() and not out.is_dir():
        raise DatagenError(f"{out}: exists and is not a folder")
    check_out_outside_panoramas(out, catalog)
    dataset_params = {**params, "catalog_sha256": catalog.fingerprint()}

    existing = _existing_params(out) if out.exists() and not overwrite else None
    if existing and manifest.param_differences(existing[1], dataset_params):
        if not overwrite:
            diffs = "; ".join(manifest.param_differences(existing[1], dataset_params))
            raise DatagenError(f"{existing[0]}: output folder holds a different dataset ({diffs}); "
                               f"use --overwrite or another --out")

    if on_error == "fail":  # fail fast, before any work, on files that are not there
        for p in catalog.panoramas:
            if not (storage.exists(p.path) if storage.is_url(p.path) else os.path.isfile(p.path)):
                raise DatagenError(f"{p.path}: panorama file does not exist (pano {p.pano_id!r} of {catalog.source})")
    rejected = check_headers(catalog, params, on_error, allow_small)
    storage.refuse_link(out / VIEWS_DIR, out / PARTS_DIR, out / PAIRS_DIR)  # never write or delete through one
    if overwrite:
        _clear(out)
    makedirs(out / VIEWS_DIR)
    makedirs(out / PARTS_DIR)
    for folder in (out, out / VIEWS_DIR, out / PARTS_DIR):  # a killed run's temporaries: never merged
        remove_temporaries(folder)

    panos = catalog.panoramas
    step, stamp = params["panos_per_shard"], json.dumps(dataset_params, sort_keys=True)
    units = [Unit(i, str(out), panos[s:s + step], params, _unit_fingerprint(params, panos[s:s + step]),
                  on_error, False, stamp, allow_small,
                  {p.pano_id: rejected[p.pano_id] for p in panos[s:s + step] if p.pano_id in rejected})
             for i, s in enumerate(range(0, len(panos), step))]
    results: dict[int, UnitResult] = {}
    for u in units:
        r = _completed(u)
        if r is not None:
            results[u.index] = r
    todo = [u for u in units if u.index not in results]
    for u in todo:  # map_units runs a lone unit in this process: leave its threads alone then
        u.single_thread = workers > 1 and len(todo) > 1

    total = len(panos) * params["views_per_pano"]
    done = sum(r.count + len(r.skipped) * params["views_per_pano"] for r in results.values())
    with Bar("render", total, enabled=progress, unit="views", completed=done) as bar:
        on_done = lambda r: bar.advance(r.count + len(r.skipped) * params["views_per_pano"])  # noqa: E731
        for r in map_units(render_unit, todo, workers, on_done=on_done, executor=executor,
                           ray_address=ray_address):
            results[r.index] = r

    ordered = [results[u.index] for u in units]
    skipped = [s for r in ordered for s in r.skipped]
    if len(skipped) == len(panos):
        raise DatagenError(f"{catalog.source}: all {len(panos)} panorama(s) were skipped "
                           f"(first: {skipped[0]['reason']})")
    _merge(out, catalog, units, ordered)
    shards = [r for r in ordered if r.shard]
    section = {
        "params": {**params, "on_error": on_error, **({"allow_small": True} if allow_small else {})},
        "seed": params["seed"],
        "catalog": catalog.describe(),
        "views": sum(r.count for r in ordered),
        "panoramas": sum(r.panoramas for r in ordered),
        "outputs": {"views": VIEWS_PARQUET, "panoramas": PANORAMAS_PARQUET, "shards": VIEWS_DIR, "parts": PARTS_DIR},
        "shards": [{"path": r.shard, "count": r.count, "size": r.size, "sha256": r.sha256} for r in shards],
        "skipped": skipped,
    }
    manifest.update_dataset(out, "render", section)
    fresh = [r for r in ordered if not r.resumed]
    return RenderSummary(str(out), section["views"], len(shards), section["panoramas"], skipped,
                         time.perf_counter() - t0, len(fresh), len(ordered) - len(fresh),
                         sum(r.count for r in fresh))


def _merge(out: Path, catalog: Catalog, units: list[Unit], results: list[UnitResult]) -> None:
    tables = [manifest.read_table(_part_path(str(out), u.index), kind="views").replace_schema_metadata(None)
              for u in units]
    views = pa.concat_tables(tables) if tables else VIEW_SCHEMA.empty_table()
    manifest.write_table(out / VIEWS_PARQUET, views, kind="views")
    rows = []
    for u, r in zip(units, results):
        reasons = {s["pano_id"]: s["reason"] for s in r.skipped}
        for p in u.panoramas:
            bad = p.pano_id in reasons
            rows.append({"pano_id": p.pano_id, "pano_key": p.key, "scene_id": p.scene_id, "path": p.path,
                         "rel_path": p.rel_path, "east_m": p.east_m, "north_m": p.north_m, "up_m": p.up_m,
                         "heading_deg": p.heading_deg, "pano_pitch_deg": p.pano_pitch_deg,
                         "pano_roll_deg": p.pano_roll_deg, "views": 0 if bad else u.params["views_per_pano"],
                         "shard": None if bad else r.shard, "skipped": reasons.get(p.pano_id, ""),
                         "sha256": r.pano_sha256.get(p.pano_id)})
    manifest.write_table(out / PANORAMAS_PARQUET, pa.Table.from_pylist(rows, schema=PANORAMA_SCHEMA),
                         kind="panoramas")

"""Panorama catalogs: a folder of images, a CSV/Parquet catalog, or the embedded samples.

A catalog row names a panorama (`pano_id`), its file (`path`, relative to the catalog file) and
optionally its scene, position and orientation:

- position: `x_m, y_m[, z_m]` (local metres: x east, y north, z up) or `lat, lon[, alt_m]` (WGS84,
  converted to east-north-up metres around the data's centroid, exactly, through ECEF);
- `heading_deg`: compass bearing of the centre column (0 = north, 90 = east), default 0;
- `pano_pitch_deg`, `pano_roll_deg`: the panorama's tilt, which rendering undoes (default 0).

Loading validates everything up front and raises one-line DatagenErrors naming the file.
"""
from __future__ import annotations

import csv
import hashlib
import math
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from datagen import DatagenError, storage
from datagen.geometry import geodetic_to_enu

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png")
REQUIRED_COLUMNS = ("pano_id", "path")
_KEY_UNSAFE = re.compile(r"[^A-Za-z0-9_-]+")


@dataclass(frozen=True)
class Panorama:
    pano_id: str
    key: str            # key-safe pano id: letters, digits, '_' and '-' only (view ids build on it)
    path: str           # absolute path of the image
    rel_path: str       # as written in the catalog (relative to the catalog's folder)
    scene_id: str
    east_m: float = math.nan
    north_m: float = math.nan
    up_m: float = math.nan
    heading_deg: float = 0.0
    pano_pitch_deg: float = 0.0
    pano_roll_deg: float = 0.0

    def record(self) -> dict:
        """Everything that defines this panorama's views except the file's bytes."""
        d = asdict(self)
        d.pop("path")
        return d


@dataclass
class Catalog:
    panoramas: list[Panorama]
    source: str                      # the folder or catalog file, absolute
    kind: str                        # "folder", "csv", "parquet" or "embedded"
    origin: dict | None = None       # {"lat", "lon", "alt_m"} when positions came as WGS84
    positions: str | None = None     # None, "enu" or "wgs84"
    extra: dict = field(default_factory=dict)

    def fingerprint(self) -> str:
        """sha256 over the rows (ids, relative paths, poses); not over image bytes or locations."""
        h = hashlib.sha256()
        for p in self.panoramas:
            h.update(repr(sorted(p.record().items())).encode())
        return h.hexdigest()

    def describe(self) -> dict:
        return {"path": self.source, "kind": self.kind, "panoramas": len(self.panoramas),
                "positions": self.positions, "origin": self.origin, "sha256": self.fingerprint()}


def pano_key(pano_id: str) -> str:
    """A key-safe form of a pano id (WebDataset keys: no dots, no slashes)."""
    return _KEY_UNSAFE.sub("-", pano_id).strip("-")


def embedded_dir() -> Path:
    """The sample panoramas shipped inside the package (work from an installed copy, no download)."""
    return Path(__file__).resolve().parents[1] / "data" / "panoramas"


def load_catalog(source: str | Path | None) -> Catalog:
    """A folder of images, a .csv/.parquet catalog, or None for the embedded samples."""
    if source is None:
        cat = _from_folder(embedded_dir())
        cat.kind = "embedded"
        return cat
    if storage.is_url(source):
        return _from_url(str(source))
    path = Path(source).expanduser()
    if not path.exists():
        raise DatagenError(f"{path}: does not exist")
    if path.is_dir():
        return _from_folder(path)
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return _from_rows(str(path.resolve()), path.resolve().parent, "csv", _read_csv(path))
    if suffix in (".parquet", ".pq"):
        return _from_rows(str(path.resolve()), path.resolve().parent, "parquet", _read_parquet(path))
    raise DatagenError(f"{path}: not a folder of panoramas or a catalog (.csv, .parquet)")


def _from_url(url: str) -> Catalog:
    """A catalog file or a folder (prefix) of images on object storage (s3://..., any fsspec URL)."""
    import io
    url = url.rstrip("/")
    base = storage.path(url).parent
    suffix = storage.path(url).suffix.lower()
    if suffix == ".csv":
        text = storage.read_bytes(url).decode("utf-8-sig", errors="strict")
        reader = csv.DictReader(io.StringIO(text, newline=""))
        header = [h.strip() for h in (reader.fieldnames or [])]
        reader.fieldnames = header
        return _from_rows(url, base, "csv", (header, [dict(r) for r in reader]))
    if suffix in (".parquet", ".pq"):
        import pyarrow as pa
        import pyarrow.parquet as pq
        try:
            table = pq.read_table(io.BytesIO(storage.read_bytes(url)))
        except pa.ArrowException as e:
            raise DatagenError(f"{url}: unreadable Parquet: {e}") from e
        return _from_rows(url, base, "parquet", (table.column_names, table.to_pylist()))
    names = [n for n in storage.listdir(url) if n.lower().endswith(IMAGE_EXTENSIONS)]
    if not names:
        raise DatagenError(f"{url}: no panorama images ({', '.join(IMAGE_EXTENSIONS)}) under this URL")
    rows = [{"pano_id": n.rsplit(".", 1)[0], "path": n} for n in names]
    return _from_rows(url, storage.path(url), "folder", (list(rows[0]), rows))


def _from_folder(folder: Path) -> Catalog:
    folder = folder.resolve()
    try:
        files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)
    except OSError as e:
        raise DatagenError(f"{folder}: cannot list folder: {e.strerror or e}") from e
    if not files:
        raise DatagenError(f"{folder}: no panorama images ({', '.join(IMAGE_EXTENSIONS)}) in this folder")
    rows = [{"pano_id": f.stem, "path": f.name} for f in files]
    return _from_rows(str(folder), folder, "folder", (list(rows[0]), rows))


def _read_csv(path: Path) -> tuple[list[str], list[dict]]:
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            reader = csv.DictReader(f)
            header = [h.strip() for h in (reader.fieldnames or [])]
            reader.fieldnames = header
            rows = [dict(r) for r in reader]
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise DatagenError(f"{path}: unreadable CSV: {e}") from e
    return header, rows


def _read_parquet(path: Path) -> tuple[list[str], list[dict]]:
    import pyarrow as pa
    import pyarrow.parquet as pq
    try:
        table = pq.read_table(path)
    except (pa.ArrowException, OSError) as e:
        raise DatagenError(f"{path}: unreadable Parquet: {e}") from e
    return table.column_names, table.to_pylist()


def _number(where: str, col: str, value) -> float:
    if value is None or (isinstance(value, str) and not value.strip()):
        return math.nan
    try:
        return float(value)
    except (TypeError, ValueError):
        raise DatagenError(f"{where}: {col} {value!r} is not a number") from None


def _from_rows(src: str, base: Path, kind: str, table: tuple[list[str], list[dict]]) -> Catalog:
    """Validate catalog rows; `src` names the catalog in errors, `base` resolves relative paths."""
    header, rows = table
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        raise DatagenError(f"{src}: catalog is missing column(s) {', '.join(missing)} "
                           f"(needs {', '.join(REQUIRED_COLUMNS)})")
    if not rows:
        raise DatagenError(f"{src}: catalog has no rows")
    cols = set(header)
    enu = {"x_m", "y_m"} <= cols
    wgs = {"lat", "lon"} <= cols
    if enu and wgs:
        raise DatagenError(f"{src}: catalog has both x_m/y_m and lat/lon positions; give one")
    for c in ("x_m", "y_m", "lat", "lon"):
        if c in cols and not (enu or wgs):
            pair = "x_m and y_m" if c in ("x_m", "y_m") else "lat and lon"
            raise DatagenError(f"{src}: catalog has {c} but not both {pair}")
    first_line = 2 if kind == "csv" else 1  # CSV line numbers count the header
    label = "line" if kind == "csv" else "row"

    ids, keys, coords, parsed = {}, {}, [], []
    for i, r in enumerate(rows):
        where_row = f"{src}: {label} {i + first_line}"
        pid = r.get("pano_id")
        pid = "" if pid is None else str(pid).strip()
        if not pid:
            raise DatagenError(f"{where_row}: empty pano_id")
        if pid in ids:
            raise DatagenError(f"{src}: duplicate pano_id {pid!r} ({label}s {ids[pid]} and {i + first_line})")
        ids[pid] = i + first_line
        key = pano_key(pid)
        if not key:
            raise DatagenError(f"{where_row}: pano_id {pid!r} has no letters or digits to build view ids from")
        if key in keys:
            raise DatagenError(f"{src}: pano ids {keys[key]!r} and {pid!r} both become key {key!r} "
                               f"once made key-safe (letters, digits, '_', '-'); rename one")
        keys[key] = pid
        rel = "" if r.get("path") is None else str(r["path"]).strip()
        if not rel:
            raise DatagenError(f"{where_row}: empty path for pano {pid!r}")
        where_pano = f"{where_row} (pano {pid!r})"
        scene = r.get("scene_id")
        scene = pid if scene is None or not str(scene).strip() else str(scene).strip()
        vals = {}
        for c, lo, hi in (("heading_deg", -360.0, 360.0), ("pano_pitch_deg", -90.0, 90.0),
                          ("pano_roll_deg", -180.0, 180.0)):
            v = _number(where_pano, c, r.get(c)) if c in cols else 0.0
            if math.isnan(v):
                raise DatagenError(f"{where_pano}: {c} is empty or NaN")
            if not lo <= v <= hi:
                raise DatagenError(f"{where_pano}: {c} {v:g} is outside [{lo:g}, {hi:g}]")
            vals[c] = v
        if enu or wgs:
            names = ("x_m", "y_m", "z_m") if enu else ("lat", "lon", "alt_m")
            xyz = []
            for c in names:
                v = _number(where_pano, c, r.get(c)) if c in cols else 0.0
                if not math.isfinite(v):
                    raise DatagenError(f"{where_pano}: position {c} is empty, NaN or infinite")
                xyz.append(v)
            if wgs and not -90.0 <= xyz[0] <= 90.0:
                raise DatagenError(f"{where_pano}: lat {xyz[0]:g} is outside [-90, 90]")
            if wgs and not -360.0 <= xyz[1] <= 360.0:
                raise DatagenError(f"{where_pano}: lon {xyz[1]:g} is outside [-360, 360]")
            coords.append(xyz)
        full = (rel if storage.is_url(rel) else storage.join(base, rel)) if storage.is_url(base) \
            else (base / rel).resolve()
        parsed.append(dict(pano_id=pid, key=key, path=str(full), rel_path=rel, scene_id=scene, **vals))

    origin, positions = None, None
    if enu:
        positions = "enu"
        pos = np.asarray(coords, float)
    elif wgs:
        positions = "wgs84"
        ll = np.asarray(coords, float)
        origin = wgs84_centroid(ll[:, 0], ll[:, 1], ll[:, 2])
        pos = geodetic_to_enu(ll[:, 0], ll[:, 1], ll[:, 2], origin["lat"], origin["lon"], origin["alt_m"])
    panos = []
    for i, d in enumerate(parsed):
        if positions:
            d.update(east_m=float(pos[i, 0]), north_m=float(pos[i, 1]), up_m=float(pos[i, 2]))
        panos.append(Panorama(**d))
    return Catalog(panos, src, kind, origin, positions)


def wgs84_centroid(lat, lon, alt) -> dict:
    """Origin of the local ENU frame: mean latitude, circular-mean longitude, mean altitude.

    Any origin gives exact ENU coordinates (the conversion goes through ECEF); a central one
    keeps 'up' close to the local vertical everywhere in the data.
    """
    lon_r = np.deg2rad(np.asarray(lon, float))
    lon0 = float(np.rad2deg(np.arctan2(np.sin(lon_r).mean(), np.cos(lon_r).mean())))
    return {"lat": float(np.mean(lat)), "lon": lon0, "alt_m": float(np.mean(alt))}

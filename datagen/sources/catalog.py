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
from decimal import Decimal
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


VIEW_DIGITS = 8  # view numbers in a view id (views.samples.view_ids: 4, more for > 10**4 views)
MAX_KEY_BYTES = storage.NAME_MAX - len(f"_{'0' * VIEW_DIGITS}.json")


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
        try:
            text = storage.read_bytes(url).decode("utf-8-sig", errors="strict")
        except UnicodeDecodeError as e:
            raise DatagenError(f"{url}: unreadable CSV: {e}") from e
        return _from_rows(url, base, "csv", _csv_table(url, io.StringIO(text, newline="")))
    if suffix in (".parquet", ".pq"):
        return _from_rows(url, base, "parquet", _parquet_table(url, io.BytesIO(storage.read_bytes(url))))
    names = [n for n in storage.listdir(url) if n.lower().endswith(IMAGE_EXTENSIONS)]
    if not names:
        raise DatagenError(f"{url}: no panorama images ({', '.join(IMAGE_EXTENSIONS)}) under this URL")
    rows = [{"pano_id": n.rsplit(".", 1)[0], "path": n} for n in names]
    return _from_rows(url, storage.path(url), "folder", (list(rows[0]), rows, None))


def _from_folder(folder: Path) -> Catalog:
    folder = folder.resolve()
    try:
        files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)
    except OSError as e:
        raise DatagenError(f"{folder}: cannot list folder: {e.strerror or e}") from e
    if not files:
        raise DatagenError(f"{folder}: no panorama images ({', '.join(IMAGE_EXTENSIONS)}) in this folder")
    rows = [{"pano_id": f.stem, "path": f.name} for f in files]
    return _from_rows(str(folder), folder, "folder", (list(rows[0]), rows, None))


def _check_header(src: str, header: list[str], where: str) -> None:
    """A column named twice is ambiguous (csv.DictReader would silently keep the last one)."""
    seen = set()
    for name in header:
        if name and name in seen:
            raise DatagenError(f"{src}: {where}: column {name!r} appears more than once; keep one")
        seen.add(name)


def _csv_table(src: str, f) -> tuple[list[str], list[dict], list[int]]:
    """(header, rows, CSV line number of each row) from an open text stream."""
    try:
        reader = csv.DictReader(f)
        header = [h.strip() for h in (reader.fieldnames or [])]
        _check_header(src, header, "line 1")
        reader.fieldnames = header
        rows, lines = [], []
        for r in reader:
            if None in r:  # more fields than header columns: an unquoted comma shifts every later column
                raise DatagenError(f"{src}: line {reader.line_num}: {len(header) + len(r[None])} values for "
                                   f"{len(header)} header columns (quote values that contain commas)")
            rows.append(r)
            lines.append(reader.line_num)
    except (UnicodeDecodeError, csv.Error) as e:
        raise DatagenError(f"{src}: unreadable CSV: {e}") from e
    return header, rows, lines


def _read_csv(path: Path) -> tuple[list[str], list[dict], list[int]]:
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            return _csv_table(str(path.resolve()), f)
    except OSError as e:
        raise DatagenError(f"{path}: unreadable CSV: {e}") from e


def _parquet_table(src: str, source) -> tuple[list[str], list[dict], None]:
    """(header, rows, None) of a Parquet file (a local path or a file object); names checked first."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    try:
        pf = pq.ParquetFile(source)
        _check_header(src, pf.schema_arrow.names, "schema")
        table = pf.read(use_threads=False)  # see shards/manifest.read_table
    except (pa.ArrowException, OSError) as e:
        detail = " ".join(str(e).split())  # arrow messages span lines; errors are one line
        raise DatagenError(f"{src}: unreadable Parquet: {detail}") from e
    return table.column_names, table.to_pylist(), None


def _read_parquet(path: Path) -> tuple[list[str], list[dict], None]:
    return _parquet_table(str(path.resolve()), str(path))


# Spellings that pandas and spreadsheets write for a missing value: as an id they are almost
# certainly a lost value, not a name (a NaN scene_id column would put every panorama in scene "nan").
MISSING_MARKERS = frozenset(s.lower() for s in (
    "nan", "-nan", "+nan", "none", "null", "na", "n/a", "#n/a", "#na", "<na>", "nat"))
# Plain decimal numbers only: float() alone would also take '1_000'.
_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|[+-]?(?:nan|inf|infinity)", re.IGNORECASE)
ENU_LIMIT_M = 1e7               # |x_m|, |y_m|, |z_m|: beyond this no position on or near Earth
ALT_RANGE_M = (-1e4, 1e5)       # alt_m: deepest trench to the edge of space


def _text(where: str, col: str, value) -> str:
    """A text cell ('' when missing); integers are taken as written, other types are refused."""
    if value is None:
        return ""
    if isinstance(value, int) and not isinstance(value, bool):
        return str(value)
    if not isinstance(value, str):
        raise DatagenError(f"{where}: {col} {value!r} is a {type(value).__name__}, not text")
    text = value.strip()
    if text.lower() in MISSING_MARKERS:
        raise DatagenError(f"{where}: {col} {value!r} reads as a missing value; "
                           f"leave the cell empty for the default or give a real name")
    return text


def _number(where: str, col: str, value) -> float:
    """A numeric cell (NaN when missing); booleans, '1_000' and other non-numbers are refused."""
    if value is None:
        return math.nan
    if isinstance(value, (int, float, Decimal)) and not isinstance(value, bool):
        try:
            return float(value)
        except OverflowError:
            raise DatagenError(f"{where}: {col} {value!r} is too large") from None
    if isinstance(value, str):
        text = value.strip()
        if not text:
            return math.nan
        if _NUMBER.fullmatch(text):
            return float(text)
        raise DatagenError(f"{where}: {col} {value!r} is not a number")
    raise DatagenError(f"{where}: {col} {value!r} is a {type(value).__name__}, not a number")


def _position(where: str, names: tuple[str, ...], row: dict, cols: set) -> list[float]:
    """One row's position, finite and within a plausible range (x_m/y_m/z_m or lat/lon/alt_m)."""
    xyz = []
    for c in names:
        raw = row.get(c) if c in cols else 0.0
        v = _number(where, c, raw)
        if not math.isfinite(v):
            empty = raw is None or (isinstance(raw, str) and not raw.strip())
            raise DatagenError(f"{where}: position {c} is empty" if empty else
                               f"{where}: position {c} {raw!r} is not finite")
        if c in ("x_m", "y_m", "z_m"):
            lo, hi = -ENU_LIMIT_M, ENU_LIMIT_M
        else:
            lo, hi = {"lat": (-90.0, 90.0), "lon": (-180.0, 180.0), "alt_m": ALT_RANGE_M}[c]
        if not lo <= v <= hi:
            raise DatagenError(f"{where}: position {c} {v:g} is outside [{lo:g}, {hi:g}]")
        xyz.append(v)
    return xyz


def _from_rows(src: str, base: Path, kind: str, table: tuple[list[str], list[dict], list[int] | None]) -> Catalog:
    """Validate catalog rows; `src` names the catalog in errors, `base` resolves relative paths."""
    header, rows, numbers = table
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
    label = "line" if kind == "csv" else "row"  # CSV: line in the file; otherwise 1-based data row
    numbers = numbers or range(1, len(rows) + 1)

    ids, keys, coords, parsed = {}, {}, [], []
    for n, r in zip(numbers, rows):
        where_row = f"{src}: {label} {n}"
        pid = _text(where_row, "pano_id", r.get("pano_id"))
        if not pid:
            raise DatagenError(f"{where_row}: empty pano_id")
        if pid in ids:
            raise DatagenError(f"{src}: duplicate pano_id {pid!r} ({label}s {ids[pid]} and {n})")
        ids[pid] = n
        key = pano_key(pid)
        if not key:
            raise DatagenError(f"{where_row}: pano_id {pid!r} has no letters or digits to build view ids from")
        too_long = storage.name_problem(f"{key}_{'0' * VIEW_DIGITS}.json")  # the longest view file name
        if too_long:
            raise DatagenError(f"{where_row}: pano_id {pid!r} is too long to name its views' files ({too_long}): "
                               f"at most {MAX_KEY_BYTES} bytes once made key-safe")
        if key in keys:
            raise DatagenError(f"{src}: pano ids {keys[key]!r} and {pid!r} both become key {key!r} "
                               f"once made key-safe (letters, digits, '_', '-'); rename one")
        keys[key] = pid
        where_pano = f"{where_row} (pano {pid!r})"
        rel = _text(where_pano, "path", r.get("path"))
        if not rel:
            raise DatagenError(f"{where_row}: empty path for pano {pid!r}")
        scene = _text(where_pano, "scene_id", r.get("scene_id")) or pid
        vals = {}
        for c, lo, hi in (("heading_deg", -360.0, 360.0), ("pano_pitch_deg", -90.0, 90.0),
                          ("pano_roll_deg", -180.0, 180.0)):
            v = _number(where_pano, c, r.get(c)) if c in cols else 0.0
            if math.isnan(v):
                raise DatagenError(f"{where_pano}: {c} {r.get(c)!r} is empty or NaN")
            if not lo <= v <= hi:
                raise DatagenError(f"{where_pano}: {c} {v:g} is outside [{lo:g}, {hi:g}]")
            vals[c] = v
        if enu or wgs:
            coords.append(_position(where_pano, ("x_m", "y_m", "z_m") if enu else ("lat", "lon", "alt_m"), r, cols))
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
    keeps 'up' close to the local vertical everywhere in the data. The sums are exactly rounded
    (math.fsum), so the origin, and with it every position, does not depend on the row order.
    """
    lat, lon, alt = ([float(v) for v in np.ravel(np.asarray(a, float))] for a in (lat, lon, alt))
    s = math.fsum(math.sin(math.radians(v)) for v in lon)
    c = math.fsum(math.cos(math.radians(v)) for v in lon)
    return {"lat": math.fsum(lat) / len(lat), "lon": math.degrees(math.atan2(s, c)),
            "alt_m": math.fsum(alt) / len(alt)}

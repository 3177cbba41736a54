"""`datagen stats`: pair counts per split, kind and overlap class, the order test of each split
(datagen.shards.order: the composition of consecutive runs, a p-value of "order independent of
the labels"), and a PNG of label histograms.

The histograms are drawn with OpenCV (no plotting dependency): relative yaw, pitch (both views),
geodesic angle and translation, one panel each, train and test overlaid.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from datagen import DatagenError
from datagen import geometry as geo
from datagen.shards import manifest
from datagen.shards.layout import PAIRS_PARQUET, SPLITS
from datagen.shards.order import order_report
from datagen.shards.pairs import CROSS, KINDS, SAME, counts_doc, read_pairs
from datagen.storage import atomic_write, local_folder

SPLIT_COLOURS = {"train": (200, 120, 40), "test": (40, 140, 240)}  # BGR


@dataclass
class Stats:
    data_dir: str
    counts: dict = field(default_factory=dict)  # split -> kind -> overlap -> n
    png: str | None = None
    order: dict = field(default_factory=dict)  # split -> shards.order.SplitOrder

    def total(self, split=None, kind=None, overlap=None) -> int:
        return sum(n for s, kinds in self.counts.items() if split in (None, s)
                   for k, ov in kinds.items() if kind in (None, k)
                   for o, n in ov.items() if overlap in (None, o))

    def __str__(self) -> str:
        cls = geo.OVERLAP_CLASSES
        lines = [f"{'split':6} {'kind':6} " + " ".join(f"{c:>8}" for c in cls) + f" {'total':>8}"]
        for s, kinds in self.counts.items():
            for k, ov in kinds.items():
                lines.append(f"{s:6} {k:6} " + " ".join(f"{ov[c]:8d}" for c in cls) + f" {sum(ov.values()):8d}")
        lines.append(f"{'all':13} " + " ".join(f"{self.total(overlap=c):8d}" for c in cls) + f" {self.total():8d}")
        lines += [str(o) for o in self.order.values() if o.n]
        if self.png:
            lines.append(f"histograms: {self.png}")
        return "\n".join(lines)


def count_pairs(cols) -> dict:
    """split -> same/cross -> overlap class -> number of pairs, from split, pano1, pano2, overlap columns."""
    same = np.asarray(cols["pano1"]) == np.asarray(cols["pano2"])
    split, overlap = np.asarray(cols["split"]), np.asarray(cols["overlap"])
    counts = np.zeros((len(SPLITS), len(KINDS), len(geo.OVERLAP_CLASSES)), np.int64)
    for s, name in enumerate(SPLITS):
        for k, in_kind in ((SAME, same), (CROSS, ~same)):
            for c, cls in enumerate(geo.OVERLAP_CLASSES):
                counts[s, k, c] = np.sum((split == name) & in_kind & (overlap == cls))
    return counts_doc(counts)


def read_pair_table(data_dir) -> dict:
    """The pairs.parquet columns the counts and histograms need, as numpy arrays (of a finished pair
    stage: one whose dataset.json says `writing` may have shards of two runs)."""
    path = Path(data_dir) / PAIRS_PARQUET
    if not path.exists():
        raise DatagenError(f"{path}: does not exist (run `datagen pair` first)")
    doc = manifest.check_finished(data_dir, "pair", what="stats")
    cols = ["split", "pano1", "pano2", "scene1", "overlap", "rel_yaw_deg", "pitch1_deg", "pitch2_deg", "angle_deg",
            "translation_m", "shard"]
    t = read_pairs(data_dir, columns=cols, doc=doc)
    return {c: t.column(c).to_numpy(zero_copy_only=False) for c in cols}


def histogram_panel(values: dict[str, np.ndarray], lo: float, hi: float, bins: int, title: str,
                    size=(640, 300), marks=()) -> np.ndarray:
    """One histogram panel (BGR image): each split's share per bin (train filled, test outlined)."""
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    left, right, top, bottom = 50, 10, 30, 40
    pw, ph = w - left - right, h - top - bottom
    edges = np.linspace(lo, hi, bins + 1)
    counts = {s: np.histogram(np.clip(v, lo, hi), bins=edges)[0] for s, v in values.items() if len(v)}
    hists = {s: c / c.sum() for s, c in counts.items()}  # shares: splits of any size compare
    peak = max([hh.max() for hh in hists.values()] + [1e-9])
    cv2.rectangle(img, (left, top), (left + pw, top + ph), (0, 0, 0), 1)
    for s, hh in hists.items():
        col = SPLIT_COLOURS.get(s, (0, 0, 0))
        for i, n in enumerate(hh):
            if n == 0:
                continue
            x0 = left + int(round(i * pw / bins))
            x1 = left + int(round((i + 1) * pw / bins)) - 1
            y0 = top + ph - int(round(n / peak * ph))
            if s == "train":
                cv2.rectangle(img, (x0, y0), (max(x0, x1), top + ph), col, -1)
            else:
                cv2.rectangle(img, (x0, y0), (max(x0, x1), top + ph), col, 1)
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(img, title, (left, 20), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    for t in np.linspace(lo, hi, 5):
        x = left + int(round((t - lo) / (hi - lo) * pw))
        cv2.line(img, (x, top + ph), (x, top + ph + 4), (0, 0, 0), 1)
        cv2.putText(img, f"{t:g}", (x - 12, top + ph + 18), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    for m in marks:
        x = left + int(round((m - lo) / (hi - lo) * pw))
        cv2.line(img, (x, top), (x, top + ph), (60, 60, 60), 1, cv2.LINE_AA)
    cv2.putText(img, f"{peak:.0%}" if peak >= 0.01 else f"{peak:.1%}", (4, top + 10), font, 0.4, (0, 0, 0), 1,
                cv2.LINE_AA)
    x = left + pw - 260
    for s in hists:
        cv2.rectangle(img, (x, 8), (x + 12, 20), SPLIT_COLOURS.get(s, (0, 0, 0)), -1 if s == "train" else 1)
        cv2.putText(img, f"{s} ({int(counts[s].sum())})", (x + 16, 19), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        x += 130
    return img


def stats_image(p: dict) -> np.ndarray:
    by = {s: p["split"] == s for s in SPLITS}
    t_hi = max(1.0, float(np.ceil(np.max(p["translation_m"], initial=0.0))))
    panels = [
        histogram_panel({s: p["rel_yaw_deg"][m] for s, m in by.items()}, -180, 180, 72, "relative yaw (deg)"),
        histogram_panel({s: np.r_[p["pitch1_deg"][m], p["pitch2_deg"][m]] for s, m in by.items()}, -90, 90, 72,
                        "pitch, both views (deg)"),
        histogram_panel({s: p["angle_deg"][m] for s, m in by.items()}, 0, 180, 72,
                        "geodesic angle (deg): large | small | none",
                        marks=(geo.LARGE_MAX_DEG, geo.SMALL_MAX_DEG)),
        histogram_panel({s: p["translation_m"][m] for s, m in by.items()}, 0, t_hi, 50, "translation (m)"),
    ]
    return np.vstack([np.hstack(panels[:2]), np.hstack(panels[2:])])


def dataset_stats(data_dir, *, png: str | Path | None = None, write_png: bool = True) -> Stats:
    """Counts per split/kind/overlap; writes the histogram PNG (default DIR/stats.png)."""
    data_dir = local_folder(data_dir, "DIR", "stats")
    p = read_pair_table(data_dir)
    stats = Stats(str(data_dir), count_pairs(p), order=order_report(p))
    if write_png:
        target = local_folder(png, "--png", "stats") if png else data_dir / "stats.png"
        ok, buf = cv2.imencode(".png", stats_image(p))
        if not ok:
            raise DatagenError(f"{target}: PNG encoding failed")
        with atomic_write(target) as f:
            f.write(buf.tobytes())
        stats.png = str(target)
    return stats

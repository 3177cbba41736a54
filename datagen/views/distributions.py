"""Per-view distributions: the text a user writes for a view parameter, parsed and sampled.

    90                       a constant (also a plain number in Python or TOML)
    uniform:a:b              uniform on [a, b)  (a = b: the constant a)
    normal:mu:sigma          normal, truncated to [mu - 3 sigma, mu + 3 sigma]
    normal:mu:sigma:lo:hi    normal, truncated to [lo, hi] (lo < hi; mu need not lie inside)
    choice:v1,v2,...         one of the values, equally likely
    choice:v1,v2,...:w1,w2,...   with weights (>= 0, not all 0; normalised)
    grid:a:b                 not random: view k of n takes a + (b - a) k / n  (e.g. yaws 0, 22.5, ... for n = 16)

Numbers are decimals or fractions p/q ("4/3"). Every sample of n values takes exactly n draws of
its generator (inverse-CDF truncation, no rejection), so a distribution never shifts another
stream; constants and grids take none. Errors are one line naming the option and the problem.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from datagen import DatagenError

KINDS = ("constant", "uniform", "normal", "choice", "grid")
NORMAL_SIGMAS = 3.0  # the default truncation of normal:mu:sigma


def _number(text: str, name: str, spec: str) -> float:
    t = text.strip()
    try:
        if "/" in t:
            p, q = t.split("/")
            v = float(p) / float(q)
        else:
            v = float(t)
    except (ValueError, ZeroDivisionError):
        raise DatagenError(f"{name} {spec!r}: {t!r} is not a number") from None
    if not math.isfinite(v):
        raise DatagenError(f"{name} {spec!r}: {t!r} is not finite")
    return v


def _r(v: float) -> str:
    """A float as the canonical text writes it (shortest repr, integers without .0)."""
    return str(int(v)) if float(v).is_integer() and abs(v) < 1e15 else repr(float(v))


@dataclass(frozen=True)
class Dist:
    """A parsed distribution: kind, its numbers, and (choice) weights summing to 1."""

    kind: str
    values: tuple
    weights: tuple = ()

    @property
    def text(self) -> str:
        """The canonical text (what dataset.json records; equal distributions give equal text)."""
        v = self.values
        if self.kind == "constant":
            return _r(v[0])
        if self.kind == "choice":
            body = ",".join(map(_r, v))
            even = all(abs(w - self.weights[0]) <= 1e-15 for w in self.weights)
            return f"choice:{body}" + ("" if even else ":" + ",".join(map(_r, self.weights)))
        return f"{self.kind}:" + ":".join(map(_r, v))

    @property
    def is_constant(self) -> bool:
        return self.kind == "constant"

    @property
    def support(self) -> tuple[float, float]:
        """The smallest and largest value a sample can take."""
        v = self.values
        if self.kind == "constant":
            return v[0], v[0]
        if self.kind == "normal":
            return v[2], v[3]
        if self.kind == "choice":
            used = [x for x, w in zip(v, self.weights) if w > 0]
            return min(used), max(used)
        return min(v[0], v[1]), max(v[0], v[1])

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """n values (float64); n draws of rng (none for constants and grids)."""
        v = self.values
        if self.kind == "constant":
            return np.full(n, float(v[0]))
        if self.kind == "uniform":
            return rng.uniform(v[0], v[1], n)
        if self.kind == "grid":
            return v[0] + (v[1] - v[0]) * (np.arange(n, dtype=np.float64) / n)
        if self.kind == "normal":
            from scipy.special import ndtr, ndtri
            mu, sigma, lo, hi = v
            a, b = ndtr((lo - mu) / sigma), ndtr((hi - mu) / sigma)
            x = mu + sigma * ndtri(rng.uniform(a, b, n))
            return np.clip(x, lo, hi)  # ndtri's last-ulp round-off must not step outside
        idx = np.searchsorted(np.cumsum(self.weights), rng.uniform(0.0, 1.0, n), side="right")
        return np.asarray(v, np.float64)[np.minimum(idx, len(v) - 1)]


def parse_dist(spec, name: str, *, lo: float | None = None, hi: float | None = None,
               lo_open: bool = False, hi_open: bool = False) -> Dist:
    """The distribution `spec` (text, or a number for a constant) for option `name`; every value it
    can take must lie in the range [lo, hi] (ends open where said), else a one-line DatagenError."""
    if isinstance(spec, Dist):
        d = spec
    elif isinstance(spec, bool) or spec is None:
        raise DatagenError(f"{name} must be a number or a distribution (uniform:a:b, normal:mu:sigma, "
                           f"choice:v1,v2,..., grid:a:b), got {spec!r}")
    elif isinstance(spec, (int, float, np.integer, np.floating)):
        v = float(spec)
        if not math.isfinite(v):
            raise DatagenError(f"{name} must be finite, got {spec!r}")
        d = Dist("constant", (v,))
    elif isinstance(spec, str):
        d = _parse_text(spec, name)
    else:
        raise DatagenError(f"{name} must be a number or a distribution string, got {spec!r}")
    a, b = d.support
    bad_lo = lo is not None and (a <= lo if lo_open else a < lo)
    bad_hi = hi is not None and (b >= hi if hi_open else b > hi)
    if bad_lo or bad_hi:
        rng = f"{'(' if lo_open else '['}{'-inf' if lo is None else f'{lo:g}'}, " \
              f"{'inf' if hi is None else f'{hi:g}'}{')' if hi_open else ']'}"
        if d.is_constant:
            raise DatagenError(f"{name} {a:g} is outside {rng}")
        hint = "; set the truncation, normal:mu:sigma:lo:hi" if d.kind == "normal" else ""
        raise DatagenError(f"{name} {d.text}: values in [{a:g}, {b:g}] reach outside {rng}{hint}")
    return d


def _parse_text(spec: str, name: str) -> Dist:
    text = spec.strip()
    if not text:
        raise DatagenError(f"{name}: empty distribution")
    kind, sep, rest = text.partition(":")
    kind = kind.strip().lower()
    if not sep:
        return Dist("constant", (_number(text, name, spec),))
    fields = rest.split(":")
    if kind in ("uniform", "grid"):
        if len(fields) != 2:
            raise DatagenError(f"{name} {spec!r}: {kind} takes two numbers, {kind}:a:b")
        a, b = (_number(f, name, spec) for f in fields)
        if kind == "uniform" and a > b:
            raise DatagenError(f"{name} {spec!r}: uniform:a:b needs a <= b")
        if kind == "uniform" and a == b:
            return Dist("constant", (a,))
        return Dist(kind, (a, b))
    if kind == "normal":
        if len(fields) not in (2, 4):
            raise DatagenError(f"{name} {spec!r}: normal takes normal:mu:sigma or normal:mu:sigma:lo:hi")
        nums = [_number(f, name, spec) for f in fields]
        mu, sigma = nums[:2]
        if sigma <= 0:
            raise DatagenError(f"{name} {spec!r}: sigma must be > 0")
        lo, hi = nums[2:] if len(nums) == 4 else (mu - NORMAL_SIGMAS * sigma, mu + NORMAL_SIGMAS * sigma)
        if not lo < hi:
            raise DatagenError(f"{name} {spec!r}: the truncation needs lo < hi")
        return Dist("normal", (mu, sigma, lo, hi))
    if kind == "choice":
        if len(fields) not in (1, 2) or not fields[0].strip():
            raise DatagenError(f"{name} {spec!r}: choice takes choice:v1,v2,... or choice:v1,v2,...:w1,w2,...")
        values = tuple(_number(f, name, spec) for f in fields[0].split(","))
        if len(fields) == 2:
            weights = [_number(f, name, spec) for f in fields[1].split(",")]
            if len(weights) != len(values):
                raise DatagenError(f"{name} {spec!r}: {len(values)} values but {len(weights)} weights")
            if any(w < 0 for w in weights) or sum(weights) <= 0:
                raise DatagenError(f"{name} {spec!r}: weights must be >= 0 and not all 0")
        else:
            weights = [1.0] * len(values)
        total = math.fsum(weights)
        return Dist("choice", values, tuple(w / total for w in weights))
    raise DatagenError(f"{name} {spec!r}: unknown distribution {kind!r} (use a number, uniform:a:b, "
                       f"normal:mu:sigma[:lo:hi], choice:v1,v2,...[:w1,w2,...] or grid:a:b)")

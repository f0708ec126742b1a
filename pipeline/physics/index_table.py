"""Refractive-index tables n(w): the built-in sucrose table or a user's (``medium.index_table``).

A table is a value, not a module global: :class:`IndexTable` holds the (w, n) rows, their
metadata (source, temperature, wavelength) and the monotone PCHIP through them, and everything
that turns mass fractions into indices (:func:`pipeline.physics.diffusion.index_profile`, the
forward model's :class:`~pipeline.physics.diffusion.SeriesIndexProfile`, the report) takes the
table of the config's ``medium`` section from :func:`from_medium`. The Numba evaluation
:meth:`IndexTable.refractive_index_into` gets the PCHIP's breakpoints and coefficients as array
arguments, so a user table changes the traced rays and the fit, and no compiled kernel bakes a
table in.

Config forms (docs/data.md)::

    medium:
      index_table:
        points: [[0.0, 1.3330], [0.1, 1.3448], ...]   # or: file: my_table.csv (columns w,n)
        source: "who measured it"
        temperature_C: 20
        wavelength_nm: 589

Outputs record :meth:`IndexTable.record` (source, temperature, wavelength, range, sha256 of the
numbers; docs/formats.md).
"""

from __future__ import annotations

import csv
import functools
import hashlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
from numba import njit
from numpy.typing import ArrayLike
from scipy.interpolate import PchipInterpolator

from ..errors import InputError, read_text_input

#: Absolute slack on the w range: round-off in callers (series sums, finite volumes) may put
#: w a few ulps outside the table; such values are clipped, anything further is an error.
W_TOL = 1e-9
#: Plausible indices of a liquid at visible wavelengths (water 1.333, saturated sucrose 1.50,
#: glycerol 1.474, CaCl2 brines < 1.45); a value outside is a unit or column mistake.
N_PLAUSIBLE = (1.2, 1.8)
#: Largest table a config may give (a CSV is read whole).
MAX_ROWS = 100_000


@njit(cache=True)
def _ppoly_at(x, c, v, hint):
    """Value at v in [x[0], x[-1]] of the piecewise polynomial (x, c) in scipy's PPoly layout,
    and its interval: scipy's interval rule (x[i] <= v < x[i+1], the last interval at v = x[-1];
    ``hint`` is tried first, as scipy does with the previous point's) and term order
    (c3 + c2 s + c1 s^2 + c0 s^3 as a running sum of powers), so the value is scipy's to the bit."""
    n = x.size
    if v == x[n - 1]:
        i = n - 2
    elif x[hint] <= v < x[hint + 1]:
        i = hint
    else:
        lo, hi = 0, n - 1
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if v < x[mid]:
                hi = mid
            else:
                lo = mid
        i = lo
    s = v - x[i]
    res = 0.0
    z = 1.0
    k = c.shape[0]
    for kp in range(k):
        res = res + c[k - kp - 1, i] * z
        z *= s
    return res, i


@njit(cache=True)
def _index_kernel(w, lo, hi, tol, x, c, out):
    """n of every w, clipped to [lo, hi] when within tol; the index of the first w that is not
    (or is not finite), else -1."""
    i = 0
    for j in range(w.size):
        v = w[j]
        if not (lo - tol <= v <= hi + tol):
            return j
        out[j], i = _ppoly_at(x, c, min(max(v, lo), hi), i)
    return -1


class IndexTable:
    """A refractive-index table n(w) with its provenance, interpolated by monotone PCHIP.

    Parameters
    ----------
    w, n : array_like
        Mass fractions (strictly increasing, in [0, 1)) and indices (in ``N_PLAUSIBLE``), at
        least 2 rows.
    source : str
        Where the numbers come from (recorded in every output).
    temperature_C, wavelength_nm : float
        The conditions the table holds for.
    what : str
        How range errors name w (``"sucrose mass fraction"`` for the built-in table).
    range_name : str
        How range errors name the table's w range (``"ICUMSA table range"`` for the built-in one).
    key : str
        The config key named in errors about the table itself.

    Raises
    ------
    InputError
        If the rows are too few, not finite, not increasing in w, or implausible.
    """

    def __init__(self, w: ArrayLike, n: ArrayLike, *, source: str, temperature_C: float, wavelength_nm: float,
                 what: str = "mass fraction", range_name: str = "range of medium.index_table",
                 key: str = "medium.index_table", builtin: bool = False):
        w = np.array(w, dtype=float).ravel()
        n = np.array(n, dtype=float).ravel()
        if w.size != n.size or w.size < 2:
            raise InputError(f"{key}: needs at least 2 rows of (w, n), got {min(w.size, n.size)}.")
        if not (np.all(np.isfinite(w)) and np.all(np.isfinite(n))):
            raise InputError(f"{key}: every w and n must be a finite number.")
        if np.any((w < 0.0) | (w >= 1.0)):
            bad = w[(w < 0.0) | (w >= 1.0)][0]
            raise InputError(f"{key}: mass fraction w = {bad:g} is out of range; allowed 0 <= w < 1.")
        step = np.diff(w)
        if np.any(step <= 0.0):
            k = int(np.flatnonzero(step <= 0.0)[0])
            raise InputError(f"{key}: w must increase strictly from row to row; row {k + 2} has w = {w[k + 1]:g} "
                             f"after w = {w[k]:g}.")
        lo, hi = N_PLAUSIBLE
        if np.any((n < lo) | (n > hi)):
            k = int(np.flatnonzero((n < lo) | (n > hi))[0])
            raise InputError(f"{key}: n = {n[k]:g} (row {k + 1}) is not a plausible liquid index; allowed "
                             f"{lo:g}..{hi:g}.")
        for name, v in (("temperature_C", temperature_C), ("wavelength_nm", wavelength_nm)):
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise InputError(f"{key}.{name}: expected a finite number, got {v!r}.")
        w.flags.writeable = False
        n.flags.writeable = False
        self.w, self.n = w, n
        self.source = str(source)
        self.temperature_C = float(temperature_C)
        self.wavelength_nm = float(wavelength_nm)
        self.what, self.range_name = what, range_name
        self.builtin = bool(builtin)
        self.pchip = PchipInterpolator(w, n, extrapolate=False)
        self.dpchip = self.pchip.derivative()
        # scipy's PPoly layout for the Numba evaluation (passed as arguments: no baked-in table)
        self._x = np.ascontiguousarray(self.pchip.x, dtype=float)
        self._c = np.ascontiguousarray(self.pchip.c, dtype=float)
        # the numbers only (little-endian float64 rows): an inline table and a CSV of the same
        # values hash alike; the metadata is recorded beside the hash
        self.sha256 = hashlib.sha256(np.column_stack([w, n]).astype("<f8").tobytes()).hexdigest()

    @property
    def w_min(self) -> float:
        """Smallest mass fraction of the table."""
        return float(self.w[0])

    @property
    def w_max(self) -> float:
        """Largest mass fraction of the table."""
        return float(self.w[-1])

    def covers(self, v: float) -> bool:
        """Is ``v`` inside the table's w range (NaN is not)?"""
        return self.w_min <= v <= self.w_max

    def range_error(self, key: str, v: float) -> InputError:
        """The InputError for a mass fraction ``v`` of config key ``key`` outside the table."""
        return InputError(f"{key}: {self.what} must lie in [{self.w_min:g}, {self.w_max:g}]"
                          + ("" if self.builtin else " (the rows of medium.index_table)") + f", got {v:g}.")

    def _checked(self, x: ArrayLike) -> np.ndarray:
        a = np.asarray(x, dtype=float)
        lo, hi = self.w_min, self.w_max
        if a.size and (not np.all(np.isfinite(a)) or a.min() < lo - W_TOL or a.max() > hi + W_TOL):
            bad = a[~np.isfinite(a) | (a < lo - W_TOL) | (a > hi + W_TOL)].ravel()[0]
            raise InputError(f"w: {self.what} ({self.range_name}) must lie in [{lo:g}, {hi:g}], got {bad:.9g}.")
        return np.clip(a, lo, hi)

    def refractive_index(self, w: ArrayLike) -> np.ndarray:
        """n(w) by the table's PCHIP (exact at the rows); w within ``W_TOL`` of the range is clipped.

        Raises
        ------
        InputError
            If any ``w`` is outside the table's range (by more than ``W_TOL``) or not finite.
        """
        return self.pchip(self._checked(w))

    def refractive_index_into(self, w: np.ndarray, out: np.ndarray) -> np.ndarray:
        """:meth:`refractive_index` of a C-contiguous 1-D float array into ``out``, in one Numba
        call, equal to it to the last bit (scipy's interval rule and term order); ``out`` returned."""
        if _index_kernel(w, self.w_min, self.w_max, W_TOL, self._x, self._c, out) >= 0:
            self.refractive_index(w)  # raises with the message of the general path
        return out

    def derivative(self, w: ArrayLike) -> np.ndarray:
        """dn/dw of the same PCHIP (continuous: PCHIP is C1)."""
        return self.dpchip(self._checked(w))

    def record(self) -> dict[str, Any]:
        """What outputs record about the table (docs/formats.md)."""
        return {"source": self.source, "temperature_C": self.temperature_C, "wavelength_nm": self.wavelength_nm,
                "rows": int(self.w.size), "w_range": [self.w_min, self.w_max], "builtin": self.builtin,
                "sha256": self.sha256}

    def header_line(self) -> str:
        """One line for a report header: source, conditions, hash prefix."""
        return (f"index table: {self.source}, {self.temperature_C:g} °C, {self.wavelength_nm:g} nm, "
                f"w {self.w_min:g}..{self.w_max:g} ({self.w.size} rows, sha256 {self.sha256[:12]})")


# --------------------------------------------------------------------------- from a config


@functools.lru_cache(maxsize=1)
def builtin() -> IndexTable:
    """The default: the ICUMSA sucrose table of :mod:`pipeline.physics.sucrose`."""
    from . import sucrose

    return sucrose.TABLE


def _read_csv(path: Path, key: str, columns: tuple[str, str] = ("w", "n")) -> tuple[np.ndarray, np.ndarray]:
    """The two ``columns`` of a CSV with a header line naming them (other columns ignored; ``#``
    lines are comments)."""
    text = read_text_input(path, f"index table file ({key}.file)")
    rows = [(i + 1, line) for i, line in enumerate(text.splitlines()) if line.strip() and not line.lstrip().startswith("#")]
    a, b = columns
    if not rows:
        raise InputError(f"{path}: the table is empty; expected a header line '{a},{b}' and rows.")
    if len(rows) > MAX_ROWS + 1:
        raise InputError(f"{path}: the table has more than {MAX_ROWS} rows.")
    head = [c.strip().lower() for c in next(csv.reader([rows[0][1]]))]
    if a not in head or b not in head:
        raise InputError(f"{path}:{rows[0][0]}: the header must name columns '{a}' and '{b}', got {','.join(head)!r}.")
    ia, ib = head.index(a), head.index(b)
    x, y = [], []
    for line_no, line in rows[1:]:
        cells = next(csv.reader([line]))
        try:
            x.append(float(cells[ia]))
            y.append(float(cells[ib]))
        except (IndexError, ValueError):
            raise InputError(f"{path}:{line_no}: expected numbers in columns {a} and {b}, "
                             f"got {line.strip()[:60]!r}.") from None
    return np.array(x), np.array(y)


def _rows(spec: Any, key: str, columns: tuple[str, str], required: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray, str]:
    """The two columns of a table given as ``points`` or ``file`` in ``spec``, and where (for errors)."""
    if not isinstance(spec, dict):
        raise InputError(f"{key}: expected a mapping with 'points' or 'file', and {', '.join(map(repr, required))}.")
    missing = [k for k in required if k not in spec]
    if missing:
        raise InputError(f"{key}: missing required key '{missing[0]}' (a table says where it comes from).")
    if ("points" in spec) == ("file" in spec):
        raise InputError(f"{key}: give exactly one of 'points' (a list of [{columns[0]}, {columns[1]}]) or 'file' (a CSV).")
    if "file" in spec:
        x, y = _read_csv(Path(spec["file"]), key, columns)
        return x, y, f"{key}.file ({spec['file']})"
    pts = spec["points"]
    if not (isinstance(pts, list) and all(isinstance(p, list) and len(p) == 2 for p in pts)):
        raise InputError(f"{key}.points: expected a list of [{columns[0]}, {columns[1]}] pairs.")
    try:
        arr = np.array(pts, dtype=float).reshape(-1, 2)
    except (TypeError, ValueError):
        raise InputError(f"{key}.points: every {columns[0]} and {columns[1]} must be a number.") from None
    return arr[:, 0], arr[:, 1], f"{key}.points"


@functools.lru_cache(maxsize=16)
def _cached(spec_json: str, stamp: tuple) -> IndexTable:
    spec = json.loads(spec_json)
    w, n, where = _rows(spec, "medium.index_table", ("w", "n"), ("source", "temperature_C", "wavelength_nm"))
    return IndexTable(w, n, source=spec["source"], temperature_C=spec["temperature_C"],
                      wavelength_nm=spec["wavelength_nm"], key=where)


def _stamp(spec: Any) -> tuple:
    """What tells a table file's versions apart for the cache: its size and modification time."""
    if isinstance(spec, dict) and isinstance(spec.get("file"), str):
        try:
            st = Path(spec["file"]).stat()
            return (st.st_size, st.st_mtime_ns)
        except OSError:
            return ("missing",)
    return ()


def _spec_json(spec: Any, key: str) -> str:
    try:
        return json.dumps(spec, sort_keys=True)
    except (TypeError, ValueError):
        raise InputError(f"{key}: expected plain numbers and strings.") from None


def from_medium(medium: dict) -> IndexTable:
    """The index table of a config's ``medium`` section: ``medium['index_table']`` or the built-in.

    Parsed tables are cached (by their spec and, for a file, its size and modification time), so
    calling this once per likelihood evaluation costs a dictionary look-up.

    Raises
    ------
    InputError
        For a malformed table, naming ``medium.index_table`` (exit code 2).
    """
    spec = medium.get("index_table") if isinstance(medium, dict) else None
    if spec is None:
        return builtin()
    return _cached(_spec_json(spec, "medium.index_table"), _stamp(spec))


# --------------------------------------------------------------------------- n(z) samples


@functools.lru_cache(maxsize=16)
def _cached_samples(spec_json: str, stamp: tuple, H: float) -> tuple[np.ndarray, np.ndarray, dict]:
    key = "medium.n_samples"
    z, n, where = _rows(json.loads(spec_json), key, ("z", "n"), ("source",))
    if z.size < 2 or not (np.all(np.isfinite(z)) and np.all(np.isfinite(n))):
        raise InputError(f"{where}: needs at least 2 rows of finite (z, n).")
    if np.any(np.diff(z) <= 0.0):
        k = int(np.flatnonzero(np.diff(z) <= 0.0)[0])
        raise InputError(f"{where}: z must increase strictly from row to row; row {k + 2} has z = {z[k + 1]:g} m "
                         f"after z = {z[k]:g} m.")
    if z[0] > 0.0 or z[-1] < H:
        raise InputError(f"{where}: the samples span z = {z[0]:g}..{z[-1]:g} m but must cover the liquid, "
                         f"0..{H:g} m (tank.liquid_height).")
    lo, hi = N_PLAUSIBLE
    if np.any((n < lo) | (n > hi)):
        k = int(np.flatnonzero((n < lo) | (n > hi))[0])
        raise InputError(f"{where}: n = {n[k]:g} (row {k + 1}) is not a plausible liquid index; allowed {lo:g}..{hi:g}.")
    rec = {"kind": "n(z) samples", "source": str(json.loads(spec_json)["source"]), "rows": int(z.size),
           "z_range_m": [float(z[0]), float(z[-1])],
           "sha256": hashlib.sha256(np.column_stack([z, n]).astype("<f8").tobytes()).hexdigest()}
    z.flags.writeable = False
    n.flags.writeable = False
    return z, n, rec


def samples_from_medium(medium: dict, H: float) -> tuple[np.ndarray, np.ndarray, dict]:
    """``model: table``: the (z, n) samples of ``medium['n_samples']``, checked to cover the liquid
    depth ``H``, and their record (source, rows, z range, sha256).

    Raises
    ------
    InputError
        For missing or malformed samples, naming ``medium.n_samples`` (exit code 2).
    """
    spec = medium.get("n_samples") if isinstance(medium, dict) else None
    if spec is None:
        raise InputError("medium.n_samples: required for medium.model: table (rows [z, n] or a CSV file).")
    return _cached_samples(_spec_json(spec, "medium.n_samples"), _stamp(spec), float(H))


def record_for(medium: dict, H: float) -> dict | None:
    """What an output records about the medium's index data: the n(w) table's record for the
    concentration models, the samples' record for ``model: table``, None for the closed-form media."""
    model = medium.get("model")
    if model in ("series", "erf", "fick"):
        return from_medium(medium).record()
    if model == "table":
        return samples_from_medium(medium, H)[2]
    return None


def check_covers(table: IndexTable, key: str, v: float) -> float:
    """``v`` (config key ``key``, a mass fraction the profile reaches) if the table covers it."""
    if not table.covers(v):
        raise table.range_error(key, v)
    return v

"""The Python API of the stratified solver: trace a ray (or many) and evaluate its exact path.

:func:`trace_stratified` checks its input, packs the scene once (cached on it, :func:`_packed`)
and runs :func:`pipeline.optics.stratified.kernel._trace_kernel`; :class:`StratifiedPath` wraps
the packed tables (events, pieces, legs, panels) and evaluates positions, directions and OPL on
them exactly.  :func:`trace_stratified_many` traces rays in parallel into a
:class:`StratifiedBatch`; :func:`trace_alternative` follows the branch a path did not take.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from ...errors import InputError
from ...physics import medium as md
from ..scene import Scene
from .kernel import _eval_kernel, _many_kernel, _region_of, _trace_kernel, _xy_at_z_kernel
from .layout import (_MAXN, DEFAULT_DU, DEFAULT_NODES, E_AW, E_AX, E_AXIS, E_AZ, E_KIND, E_N1, E_N2, E_OPL,
                     E_R, E_RF, E_RT, E_S, E_SIDE, E_T, E_W, E_WIN, E_X, E_Z, EVENT_DTYPE, EVENT_NAMES, L_P0,
                     L_P1, PIECE_DTYPE, POLICIES, Q_DZ, Q_ERR, Q_KIND, Q_O0, Q_O1, Q_REG, Q_S0, Q_S1, Q_W,
                     Q_Z, Q_ZE, Q_ZS, STATUS_NAMES, Z_ONLY_KINDS)
from .quadrature import DEFAULT_MERGE_NODES, MERGE_RTOL  # noqa: F401  (MERGE_RTOL: named in the docstrings)


@dataclass
class StratifiedPath:
    """The exact laser path through a scene of z-only media (result of :func:`trace_stratified`).

    Attributes
    ----------
    events : ndarray (structured, ``EVENT_DTYPE``; a property built on first use)
        One row per interface event in path order: ``pos`` (3,), ``kind`` (``REFRACT``,
        ``REFLECT``, ``TIR``, ``EXIT``; the branch followed), ``region_from``, ``region_to``
        (box indices, -1 outside the world), ``n1``, ``n2``, ``R``, ``T``, ``weight_in``,
        ``weight`` (after the event), ``s``, ``opl`` (arc length, optical path there), ``alt_dir``
        (unit direction of the branch not followed, zeros for TIR), ``alt_weight``, ``axis`` and
        ``side`` of the face (normal axis 0/1/2 and the crossing direction +-1).
    length, opl, weight : float
        Arc length (m) and optical path length (m) at the end, and the final Fresnel weight.
    s_start : float
        Arc length at the start (0 for a laser ray; the event's for a traced branch).
    status : str
        Why the path ended (``STATUS_NAMES``).
    error_estimate : float
        Bound on the quadrature's position error anywhere on the path, m (sum over the legs of
        max|p| |dT| + |dS| from the N vs N-1 node comparison; 0 if not estimated).
    nodes : int
        Gauss-Legendre nodes per regular panel.
    legs_evaluated : int
        Distinct monotone legs integrated (repeated arches reuse them).
    frac_s, policy : float, str
        Polarisation split and branch policy the path was traced with.
    """

    length: float
    opl: float
    s_start: float
    weight: float
    status: str
    error_estimate: float
    nodes: int
    legs_evaluated: int
    frac_s: float
    policy: str
    _ev: np.ndarray = field(repr=False)
    _pieces: np.ndarray = field(repr=False)
    _legs: np.ndarray = field(repr=False)
    _panels: np.ndarray = field(repr=False)
    _media: tuple = field(repr=False)

    # ------------------------------------------------------------------ structure
    @cached_property
    def events(self) -> np.ndarray:
        """Interface events in path order (structured array, ``EVENT_DTYPE``)."""
        ev = self._ev
        events = np.empty(len(ev), EVENT_DTYPE)
        events["pos"] = ev[:, E_X:E_Z + 1]
        for name, col in (("kind", E_KIND), ("region_from", E_RF), ("region_to", E_RT),
                          ("axis", E_AXIS), ("side", E_SIDE)):
            events[name] = ev[:, col].astype(np.int64)
        for name, col in (("n1", E_N1), ("n2", E_N2), ("R", E_R), ("T", E_T),
                          ("weight_in", E_WIN), ("weight", E_W), ("s", E_S), ("opl", E_OPL),
                          ("alt_weight", E_AW)):
            events[name] = ev[:, col]
        events["alt_dir"] = ev[:, E_AX:E_AZ + 1]
        return events

    @property
    def event_positions(self) -> np.ndarray:
        """(k, 3) positions of the events (cheap: no structured array)."""
        return self._ev[:, E_X:E_Z + 1].copy()

    @property
    def pieces(self) -> np.ndarray:
        """Straight segments and curved legs in path order (structured, ``PIECE_DTYPE``)."""
        q = self._pieces
        out = np.empty(len(q), PIECE_DTYPE)
        out["curved"] = q[:, Q_KIND] == 1.0
        out["region"] = q[:, Q_REG].astype(np.int64)
        out["s0"], out["s1"] = q[:, Q_S0], q[:, Q_S1]
        out["opl0"], out["opl1"] = q[:, Q_O0], q[:, Q_O1]
        curved = out["curved"]
        out["z0"] = np.where(curved, q[:, Q_ZS], q[:, Q_Z])
        out["z1"] = np.where(curved, q[:, Q_ZE], q[:, Q_Z] + (q[:, Q_S1] - q[:, Q_S0]) * q[:, Q_DZ])
        out["weight"] = q[:, Q_W]
        out["error"] = q[:, Q_ERR]
        return out

    @property
    def n_panels(self) -> int:
        """Quadrature panels evaluated for the whole path."""
        legs = self._legs
        return int((legs[:, L_P1] - legs[:, L_P0]).sum()) if len(legs) else 0

    def event_list(self) -> list[dict]:
        """The events as a list of plain dicts (``kind`` as its name)."""
        out = []
        for e in self.events:
            d = {k: (e[k].tolist() if np.ndim(e[k]) else e[k].item()) for k in EVENT_DTYPE.names}
            d["kind"] = EVENT_NAMES[int(e["kind"])]
            out.append(d)
        return out

    # ------------------------------------------------------------------ evaluation
    def _eval(self, s: np.ndarray):
        if len(self._pieces) == 0:
            raise InputError("StratifiedPath: the path is empty (the ray started on the world's boundary).")
        if isinstance(s, (float, int, np.floating, np.integer)) and not isinstance(s, bool):
            # one arc length (the commonest call: the end point) without the array round trip
            sf = float(s)
            if not math.isfinite(sf):
                raise InputError("StratifiedPath: arc lengths must be finite numbers.")
            s = np.array([min(max(sf, self.s_start), self.length)])
        else:
            s = np.ascontiguousarray(np.asarray(s, float).ravel())
            if not np.isfinite(s).all():
                raise InputError("StratifiedPath: arc lengths must be finite numbers.")
            s = np.clip(s, self.s_start, self.length)
        pos = np.empty((len(s), 3))
        dirs = np.empty((len(s), 3))
        opl = np.empty(len(s))
        kind, par, tab, off = self._media
        _eval_kernel(self._pieces, self._legs, self._panels, kind, par, tab, off, s, pos, dirs, opl)
        return pos, dirs, opl

    def point_at(self, s: float | np.ndarray) -> np.ndarray:
        """Exact position(s) at arc length ``s`` (m, clipped to [s_start, length]): (3,) or (N, 3)."""
        pos = self._eval(s)[0]
        return pos[0] if np.ndim(s) == 0 else pos.reshape(np.shape(s) + (3,))

    def direction_at(self, s: float | np.ndarray) -> np.ndarray:
        """Unit direction(s) of the ray at arc length ``s``."""
        d = self._eval(s)[1]
        return d[0] if np.ndim(s) == 0 else d.reshape(np.shape(s) + (3,))

    def opl_at(self, s: float | np.ndarray) -> np.ndarray | float:
        """Optical path length at arc length ``s``."""
        o = self._eval(s)[2]
        return float(o[0]) if np.ndim(s) == 0 else o.reshape(np.shape(s))

    def sample(self, ds_or_n: float | int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Points along the whole path, uniformly spaced in arc length.

        Parameters
        ----------
        ds_or_n : int or float
            An int is a number of points (first at the start, last at the end); a float a
            spacing in metres (the end point is appended).

        Returns
        -------
        positions : ndarray (N, 3)
        s : ndarray (N,)
            Arc length of each point, m.
        opl : ndarray (N,)
            Optical path length of each point, m.
        """
        if isinstance(ds_or_n, (int, np.integer)) and not isinstance(ds_or_n, bool):
            if ds_or_n < 2:
                raise InputError("StratifiedPath.sample: the number of points must be at least 2.")
            s = np.linspace(self.s_start, self.length, int(ds_or_n))
        else:
            ds = float(ds_or_n)
            if not ds > 0.0 or not math.isfinite(ds):
                raise InputError("StratifiedPath.sample: the spacing must be a positive length in metres.")
            s = np.arange(self.s_start, self.length, ds)
            if len(s) == 0 or s[-1] < self.length:
                s = np.append(s, self.length)
        pos, _, opl = self._eval(s)
        return pos, s, opl

    def curved_pieces(self) -> np.ndarray:
        """Indices (into :attr:`pieces`) of the curved legs; z is monotone on each."""
        return np.flatnonzero(self._pieces[:, Q_KIND] == 1.0)

    def xy_at_z(self, piece: int, z: float | np.ndarray) -> np.ndarray:
        """Exact horizontal position (x, y) where curved leg ``piece`` is at height ``z``.

        ``z`` is clipped to the leg's z range.  Returns (2,) or (N, 2).
        """
        q = self._pieces[piece]
        if q[Q_KIND] != 1.0:
            raise InputError(f"StratifiedPath.xy_at_z: piece {piece} is a straight segment, not a curved leg.")
        zs = np.ascontiguousarray(np.atleast_1d(np.asarray(z, float)))
        lo, hi = min(q[Q_ZS], q[Q_ZE]), max(q[Q_ZS], q[Q_ZE])
        out = np.empty((len(zs), 2))
        _xy_at_z_kernel(q, self._legs, self._panels, *self._media, np.clip(zs, lo, hi), out)
        return out[0] if np.ndim(z) == 0 else out

    def crossings_at_z(self, z: float) -> np.ndarray:
        """All points (k, 3) where the curved legs of the path pass through height ``z``."""
        pts = []
        for k in self.curved_pieces():
            q = self._pieces[k]
            lo, hi = min(q[Q_ZS], q[Q_ZE]), max(q[Q_ZS], q[Q_ZE])
            if lo <= z <= hi and hi > lo:
                xy = self.xy_at_z(int(k), z)
                pts.append([xy[0], xy[1], z])
        return np.array(pts).reshape(-1, 3)


def _pack(scene: Scene) -> tuple:
    """``Scene.packed()`` less the scattering coefficients, built a few times faster (this is
    on the forward model's path: every evaluation of a fit packs a new liquid)."""
    media = scene.media
    kind = np.array([m.kind for m in media], np.int64)
    par = np.array([m.params for m in media], float)
    tabs = [m.table for m in media]
    off = np.empty(len(tabs) + 1, np.int64)
    off[0] = 0
    acc = 0
    for i, t in enumerate(tabs):
        acc += len(t)
        off[i + 1] = acc
    tab = np.concatenate(tabs).astype(float, copy=False)
    return (np.ascontiguousarray(scene.boxes, float), np.asarray(scene.box_medium, np.int64),
            kind, par, tab, off)


def _check_scene(scene: Scene) -> None:
    boxes = np.asarray(scene.boxes, float)
    for i, mi in enumerate(scene.box_medium):
        m = scene.media[int(mi)]
        name = scene.names[i] if i < len(scene.names) else str(i)
        if m.kind not in Z_ONLY_KINDS:
            raise InputError(f"scene box '{name}': the stratified solver needs a medium whose index "
                             f"depends on z only (homogeneous, stratified, linear_n2, sech), not kind {m.kind}.")
        if m.kind != md.HOMOGENEOUS:
            b = boxes[i]
            for j in range(i):
                c = boxes[j]
                if (c[0] < b[1] and b[0] < c[1] and c[2] < b[3] and b[2] < c[3]
                        and c[4] < b[5] and b[4] < c[5]):
                    raise InputError(f"scene box '{name}': a graded box must not be overlapped by a "
                                     f"box of higher priority ('{scene.names[j] if j < len(scene.names) else j}').")


_PACK_ATTR = "_stratified_packed"


def _fingerprint(scene: Scene) -> tuple:
    return (id(scene.boxes), id(scene.box_medium), id(scene.media), len(scene.media),
            tuple((id(m), m.kind, id(m.params), id(m.table)) for m in scene.media))


def _packed(scene: Scene) -> tuple:
    """Checked and packed arrays of ``scene``, cached on the object.

    Checking and packing cost ~5 us, as much as a short trace; a scene is reused for many rays
    (a beam's sub-rays, a sweep), so the result is kept on the Scene, keyed by the identity of
    its arrays and media: replacing any of them (``scene.media[0] = liquid``, a new ``boxes``
    array) repacks.  Changing the *values* of those arrays in place after tracing is not
    detected; build a new Scene (as ``tank_scene`` does) instead.
    """
    key = _fingerprint(scene)
    hit = scene.__dict__.get(_PACK_ATTR)
    if hit is not None and hit[0] == key:
        return hit[1]
    _check_scene(scene)
    packed = _pack(scene)
    scene.__dict__[_PACK_ATTR] = (key, packed)
    return packed


def _check_options(name: str, policy: str, frac_s: float, nodes: int, max_length: float, max_events: int,
                   du: float, merge_nodes: int) -> None:
    if policy not in POLICIES:
        raise InputError(f"{name}: policy must be one of {sorted(POLICIES)}, not {policy!r}.")
    if not 0.0 <= frac_s <= 1.0:
        raise InputError(f"{name}: frac_s must lie in [0, 1].")
    if not (isinstance(nodes, (int, np.integer)) and 2 <= nodes <= _MAXN - 6):
        raise InputError(f"{name}: nodes must be an integer in [2, {_MAXN - 6}].")
    if not (isinstance(merge_nodes, (int, np.integer)) and (merge_nodes == 0 or 2 <= merge_nodes <= _MAXN)):
        raise InputError(f"{name}: merge_nodes must be 0 (one panel a spline cell) or an integer in [2, {_MAXN}].")
    if not (max_length > 0.0 and math.isfinite(max_length)):
        raise InputError(f"{name}: max_length must be a positive length in metres.")
    if not (int(max_events) >= 1):
        raise InputError(f"{name}: max_events must be at least 1.")
    if not du > 0.0:
        raise InputError(f"{name}: du must be positive.")


def trace_stratified(scene: Scene, origin: np.ndarray, direction: np.ndarray, *, frac_s: float = 0.5,
                     policy: str = "dominant", max_events: int = 200, max_length: float = 3.0,
                     nodes: int = DEFAULT_NODES, du: float = DEFAULT_DU, weight: float = 1.0,
                     region: int | None = None, s0: float = 0.0, opl0: float = 0.0,
                     error_estimate: bool = True, max_legs: int = 100000,
                     merge_nodes: int = DEFAULT_MERGE_NODES) -> StratifiedPath:
    """Trace the exact path of a ray through a scene of z-only media.

    Straight lines in homogeneous boxes, invariant quadrature in graded ones, Snell refraction and
    Fresnel reflection at every face where the index jumps; at each split the branch chosen by
    ``policy`` is followed and the other one recorded in the event list.

    Parameters
    ----------
    scene : Scene
        Boxes and media (:func:`pipeline.optics.scene.tank_scene`).  Its checked, packed arrays are
        cached on it (see :func:`_packed`): build a new Scene rather than editing its arrays.
    origin, direction : array_like (3,)
        Start point (inside the world box) and direction (any length > 0).
    frac_s : float
        Fraction of the beam power that is s-polarised (Fresnel weights).
    policy : {'dominant', 'transmit', 'reflect'}
        Branch followed at a split: the larger of R and T, always the transmitted one, or always
        the reflected one.  Total internal reflection is R = 1 under every policy.
    max_events : int
        Interface events after which tracing stops.
    max_length : float
        Arc length (m) after which tracing stops (the last piece is cut there).
    nodes : int
        Gauss-Legendre nodes per regular quadrature panel (2..18); near-grazing ends use nodes + 6.
    du : float
        Panel width in u = sqrt|z - z_end| (m^0.5) for the analytic media.
    weight : float
        Initial weight of the ray.
    region : int, optional
        Box the ray starts in; default: the first box containing ``origin``.  Give it for a ray
        that starts on a face (a recorded branch: see :func:`trace_alternative`).
    s0, opl0 : float
        Arc length and optical path already travelled (``max_length`` counts from 0).
    error_estimate : bool
        Also integrate every panel with nodes - 1 to bound the quadrature error.
    max_legs : int
        Safety limit on the number of monotone legs.
    merge_nodes : int
        0 (default): one panel per spline cell, on which the integrand is analytic.  N >= 2:
        spline panels over several cells with N nodes each, accepted only where the whole-panel
        rule and its two halves agree to ``MERGE_RTOL`` (:func:`_merged_rows`).  This pays for
        splines of smooth profiles; on the sucrose profiles (whose n(w) table puts kinks into
        n(z)) panels stay at 2-4 cells and the default is faster.

    Returns
    -------
    StratifiedPath
    """
    o = np.asarray(origin, float).ravel()
    d = np.asarray(direction, float).ravel()
    # (x.x is finite exactly when every coordinate is, short of overflow: cheaper than isfinite)
    if o.shape != (3,) or not math.isfinite(float(o @ o)):
        raise InputError("trace_stratified: origin must be 3 finite coordinates.")
    dd = float(d @ d) if d.shape == (3,) else math.nan
    if not (math.isfinite(dd) and dd > 0.0):
        raise InputError("trace_stratified: direction must be 3 finite numbers, not all zero.")
    _check_options("trace_stratified", policy, frac_s, nodes, max_length, max_events, du, merge_nodes)
    boxes, box_medium, kind, par, tab, off = _packed(scene)
    if region is None:
        r0 = _region_of(boxes, o)
        if r0 < 0:
            raise InputError("trace_stratified: origin lies outside the scene's world box.")
    else:
        r0 = int(region)
        b = boxes[r0] if 0 <= r0 < len(boxes) else None
        if b is None or not (b[0] <= o[0] <= b[1] and b[2] <= o[1] <= b[3] and b[4] <= o[2] <= b[5]):
            raise InputError(f"trace_stratified: region {region} is not a box that contains the origin.")
    if not s0 < max_length:
        raise InputError("trace_stratified: s0 must be shorter than max_length.")
    st, pie, ev, leg, pan, s, opl, w, nlegs = _trace_kernel(
        boxes, box_medium, kind, par, tab, off, o, d, r0, float(weight), float(s0), float(opl0),
        float(frac_s), POLICIES[policy], int(max_events), float(max_length), int(nodes), float(du),
        bool(error_estimate), int(max_legs), int(merge_nodes))
    return StratifiedPath(
        length=float(s), opl=float(opl), s_start=float(s0), weight=float(w), status=STATUS_NAMES[st],
        error_estimate=float(pie[:, Q_ERR].sum()) if error_estimate and len(pie) else 0.0,
        nodes=int(nodes), legs_evaluated=len(leg), frac_s=float(frac_s), policy=policy, _ev=ev,
        _pieces=pie, _legs=leg, _panels=pan,
        _media=(kind, par, tab, off))


@dataclass
class StratifiedBatch:
    """Result of :func:`trace_stratified_many`: one row per ray.

    Attributes
    ----------
    end, end_direction : ndarray (N, 3)
        Exact position and unit direction at the end of each path (NaN for an empty path).
    length, opl, weight : ndarray (N,)
        Arc length, optical path length and Fresnel weight at the end.
    status : ndarray of int (N,)
        Why each path ended, an index into ``STATUS_NAMES``.
    error_estimate : ndarray (N,)
        Quadrature error bound of each path, m (0 unless requested).
    points : ndarray (N, M, 3)
        Positions at the arc lengths ``s_out`` (clipped to [0, length]); M = 0 without them.
    """

    end: np.ndarray
    end_direction: np.ndarray
    length: np.ndarray
    opl: np.ndarray
    weight: np.ndarray
    status: np.ndarray
    error_estimate: np.ndarray
    points: np.ndarray

    @property
    def status_names(self) -> list[str]:
        """``status`` as names."""
        return [STATUS_NAMES[int(k)] for k in self.status]


def trace_stratified_many(scene: Scene, origins: np.ndarray, directions: np.ndarray, *,
                          s_out: np.ndarray | None = None, frac_s: float = 0.5, policy: str = "dominant",
                          max_events: int = 200, max_length: float = 3.0, nodes: int = DEFAULT_NODES,
                          du: float = DEFAULT_DU, weight: float = 1.0, error_estimate: bool = False,
                          max_legs: int = 100000, merge_nodes: int = DEFAULT_MERGE_NODES) -> StratifiedBatch:
    """Trace many rays through a scene of z-only media in parallel (Numba ``prange``).

    Each ray is exactly the path :func:`trace_stratified` would trace from the same start with
    the same options (the same kernel, bit for bit); what comes back is its end and, optionally,
    points at given arc lengths, not the whole path object.  This is the call for sub-rays of
    a beam or parameter sweeps: no Python work per ray.

    Parameters
    ----------
    scene : Scene
        Boxes and media, as for :func:`trace_stratified`.
    origins, directions : array_like (N, 3)
        Start points (inside the world box) and directions (any length > 0); either may be a
        single (3,) row shared by all rays.
    s_out : array_like (M,) or (N, M), optional
        Arc lengths (m) at which to return positions: the same for every ray, or one row each.
    frac_s, policy, max_events, max_length, nodes, du, weight, max_legs, merge_nodes
        As for :func:`trace_stratified`.
    error_estimate : bool
        Also compute each path's quadrature error bound (costs about twice the quadrature).

    Returns
    -------
    StratifiedBatch
    """
    O = np.asarray(origins, float)
    D = np.asarray(directions, float)
    if O.ndim == 1:
        O = O[None, :]
    if D.ndim == 1:
        D = D[None, :]
    if O.ndim != 2 or O.shape[1] != 3 or D.ndim != 2 or D.shape[1] != 3:
        raise InputError("trace_stratified_many: origins and directions must be (N, 3) arrays (or one (3,) row).")
    N = max(len(O), len(D))
    if len(O) not in (1, N) or len(D) not in (1, N):
        raise InputError("trace_stratified_many: origins and directions must have the same number of rows.")
    # always writable copies: a read-only view (what broadcast_to leaves of an (N, 3) input) is
    # another Numba type, and each type compiles the parallel kernel anew (a minute or two)
    O = np.array(np.broadcast_to(O, (N, 3)), order="C")
    D = np.array(np.broadcast_to(D, (N, 3)), order="C")
    if not np.isfinite(O).all():
        raise InputError("trace_stratified_many: origins must be finite coordinates.")
    dd = np.einsum("ij,ij->i", D, D)
    if not (np.isfinite(dd).all() and (dd > 0.0).all()):
        raise InputError("trace_stratified_many: directions must be finite and not all zero.")
    _check_options("trace_stratified_many", policy, frac_s, nodes, max_length, max_events, du, merge_nodes)
    boxes, box_medium, kind, par, tab, off = _packed(scene)
    inside = ((O[:, None, 0] >= boxes[:, 0]) & (O[:, None, 0] <= boxes[:, 1]) & (O[:, None, 1] >= boxes[:, 2])
              & (O[:, None, 1] <= boxes[:, 3]) & (O[:, None, 2] >= boxes[:, 4]) & (O[:, None, 2] <= boxes[:, 5]))
    out_rows = np.flatnonzero(~inside.any(axis=1))
    if len(out_rows):
        raise InputError(f"trace_stratified_many: origin {int(out_rows[0])} lies outside the scene's world box.")
    if s_out is None:
        S = np.zeros((N, 0))
    else:
        S = np.asarray(s_out, float)
        if S.ndim == 0:
            S = S[None]
        if S.ndim == 1:
            S = S[None, :]
        if S.ndim != 2 or S.shape[0] not in (1, N) or not np.isfinite(S).all():
            raise InputError("trace_stratified_many: s_out must be finite arc lengths, (M,) or (N, M).")
        S = np.array(np.broadcast_to(S, (N, S.shape[1])), order="C")  # writable, as O and D
    M = S.shape[1]
    end, end_dir = np.empty((N, 3)), np.empty((N, 3))
    length, opl, w, err = np.empty(N), np.empty(N), np.empty(N), np.empty(N)
    status = np.empty(N, np.int64)
    pts = np.empty((N, M, 3))
    _many_kernel(boxes, box_medium, kind, par, tab, off, O, D, float(weight), float(frac_s), POLICIES[policy],
                 int(max_events), float(max_length), int(nodes), float(du), bool(error_estimate), int(max_legs),
                 int(merge_nodes), S, end, end_dir, length, opl, w, status, err, pts)
    return StratifiedBatch(end=end, end_direction=end_dir, length=length, opl=opl, weight=w, status=status,
                           error_estimate=err if error_estimate else np.zeros(N), points=pts)


def trace_alternative(scene: Scene, path: StratifiedPath, event: int, **kwargs) -> StratifiedPath:
    """Trace the branch that ``path`` did not follow at event number ``event``.

    It starts at the event's position with the recorded direction and weight, in the region on
    the side it leaves into, with the arc length and optical path of the event; ``kwargs`` go to
    :func:`trace_stratified` (same ``frac_s`` and policy as the parent by default).
    """
    e = path.events[event]
    if not e["alt_weight"] > 0.0:
        raise InputError(f"trace_alternative: event {event} ({EVENT_NAMES[int(e['kind'])]}) has no other branch.")
    ax, side = int(e["axis"]), int(e["side"])
    going = 1 if e["alt_dir"][ax] > 0 else -1
    # the alternative of a refraction is the reflection (stays on the incoming side) and vice versa
    region = int(e["region_to"]) if going == side else int(e["region_from"])
    kwargs.setdefault("frac_s", path.frac_s)
    kwargs.setdefault("policy", path.policy)
    return trace_stratified(scene, e["pos"], e["alt_dir"], weight=float(e["alt_weight"]), region=region,
                            s0=float(e["s"]), opl0=float(e["opl"]), **kwargs)

"""The beam's image, not only its central ray: a fan of sub-rays across the laser's width.

The forward model (:class:`pipeline.infer.forward.ForwardModel`) follows the laser's central ray.
Where the index profile is sharp compared with the beam's width, the sub-rays across that width
take different paths: part of the beam bends down into the layer and part goes on, and the bent
part's sub-rays gather into caustics (bright streaks) and spread again at every turn.  The
central ray then need not lie on any bright streak of the photo (tests/data/split_scene: ~2 px
off the first dive's ridge, ~40 px off the second dive's).

What a user calls "the beam" on such a photo, and what extraction follows, is a bright streak of
the part that bends (docs/extraction.md, "A beam that splits").  :func:`bundle_centre` defines it
from the projected sub-rays (each an image curve, :func:`fan_curves`): the bundle starts as the
whole beam; where it first parts, the part nearest the central ray goes on (the part that bends
with it, the branch the forward model and the fit follow); where that part parts again at a turn,
its most powerful part goes on.  The beam is the ridge of the bundle's streaks seen at the beam's
resolution (:func:`streak_sigma_px`).  Before any parting (a smooth profile) the bundle is the
whole beam and its ridge is the central ray's curve to a few hundredths of a pixel.
:func:`beam_image` does it all for a forward model's parameters and says where the ridge is
clear of the part that went on, and (:class:`Bundle`) where the image cannot localise the beam: other
streaks of it beside its own, the ridge's jumps between streaks, the bounce tips where a spread
beam's streak goes into the glass (:func:`tip_rows`; what
:meth:`.guide.Guide.unresolved` flags); :func:`sub_ray_nodes` gives the renderer's own sub-rays (their
heights and elevations: in a horizontally stratified liquid a sideways offset or tilt only moves
a sub-ray in depth), so that on a render the prediction is that render's streaks.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

#: Shortest stretch of the ridge between its jumps that is the beam (px of arc, 15 beam sigmas
#: of 2 px): at the turns and bounces the bent part's streaks cross and swap and the ridge jumps
#: between them in pieces of a few px (:func:`beam_image`).
MIN_PIECE_PX = 30.0
#: Most sub-rays of a guide's fan (:func:`guide_fan`): a photo's render may need thousands for a
#: continuous beam (docs/extraction.md, "Continuous beams"), each one forward-model evaluation
#: (~6 ms) for a guide whose tube is >= 3 px wide.  On tests/data/split_scene (8192 sub-rays) the
#: image's Gaussian centre lies 0.21 px (median; 95th percentile 0.67 px) from the 96-sub-ray ridge
#: on the visible stretches; a 1024-sub-ray fan's bundle rule takes another streak there.
GUIDE_SUB_RAYS = 96


@dataclass
class Fan:
    """Offsets of sub-rays from the laser's central ray: ``dz`` (m, in height), ``tilt`` (rad, in
    elevation) and their share of the laser's power ``weight`` (sums to 1)."""

    dz: np.ndarray
    tilt: np.ndarray
    weight: np.ndarray


def sub_ray_nodes(laser: dict, count: int, seed: int = 0) -> Fan:
    """The renderer's own ``count`` sub-rays (``render.sub_rays``, ``render.seed``) as height and
    elevation offsets, each 1/count of the power."""
    from ...render.photons import laser_rays
    pos, dirs = laser_rays(laser, int(count), int(seed))
    d = np.asarray(laser["direction"], float)
    el0 = np.arctan2(d[2], np.hypot(d[0], d[1]))
    el = np.arctan2(dirs[:, 2], np.hypot(dirs[:, 0], dirs[:, 1]))
    return Fan(pos[:, 2] - float(laser["position"][2]), el - el0, np.full(len(pos), 1.0 / len(pos)))


def guide_fan(config: dict) -> Fan:
    """The fan a guide predicts with: the renderer's own sub-rays (``render.sub_rays``,
    ``render.seed``), at most GUIDE_SUB_RAYS of them."""
    r = config.get("render") or {}
    return sub_ray_nodes(config["laser"], min(int(r.get("sub_rays", 96)), GUIDE_SUB_RAYS), int(r.get("seed", 0)))


def fan_curves(model, theta: dict, photo: int, fan: Fan) -> list[np.ndarray]:
    """The image curve of each sub-ray: ``model(theta, photo)`` with the laser raised by ``dz`` and
    tilted by ``tilt`` (added to ``theta``'s ``laser_dz`` and ``laser_tilt``)."""
    dz0, t0 = float(theta.get("laser_dz", 0.0)), float(theta.get("laser_tilt", 0.0))
    return [np.asarray(model({**theta, "laser_dz": dz0 + dz, "laser_tilt": t0 + t}, photo), float)
            for dz, t in zip(fan.dz, fan.tilt, strict=True)]


def _as_function(curve: np.ndarray, xs: np.ndarray, axis: np.ndarray, gap_px: float) -> np.ndarray | None:
    """The curve's offset across ``axis`` at the positions ``xs`` along it (NaN where it is not
    seen: across a gap over ``gap_px``, outside its span, after it turns back along ``axis``)."""
    u = curve @ axis
    v = curve @ np.array([-axis[1], axis[0]])
    back = np.flatnonzero(np.diff(u) < 0)
    if len(back):  # it turns back (an end wall's reflection): the beam is the stretch before
        u, v = u[:back[0] + 1], v[:back[0] + 1]
    keep = np.r_[True, np.diff(u) > 0]
    u, v = u[keep], v[keep]
    du = np.diff(u)
    if len(u) < 2:
        return np.full(len(xs), np.nan)
    out = np.interp(xs, u, v, left=np.nan, right=np.nan)
    # a step longer than gap_px is no part of the beam (the bottom glass, what the camera cannot see)
    big = np.nonzero(np.hypot(du, np.diff(v)) > gap_px)[0]
    for j in big:
        out[(xs > u[j]) & (xs < u[j + 1])] = np.nan
    return out


def _ridge(v: np.ndarray, w: np.ndarray, sigma_px: float, near: float | None = None) -> float:
    """Where the summed profiles of sub-ray streaks at offsets ``v`` (weights ``w``), each a
    Gaussian of sd ``sigma_px``, peak (to 0.01 px: a parabola through the best of a 0.05 px grid);
    with ``near``, the local peak nearest that offset."""
    if len(v) == 1 or sigma_px <= 0:
        return float(np.sum(w * v) / w.sum())
    h = 0.05
    grid = np.arange(v.min() - 2.0 * sigma_px, v.max() + 2.0 * sigma_px + h, h)
    prof = np.exp(-0.5 * ((grid[:, None] - v[None, :]) / sigma_px) ** 2) @ w
    if near is None:
        j = int(np.argmax(prof))
    else:
        peaks = np.flatnonzero((prof[1:-1] >= prof[:-2]) & (prof[1:-1] > prof[2:])) + 1
        j = int(peaks[np.argmin(np.abs(grid[peaks] - near))]) if len(peaks) else int(np.argmax(prof))
    if 0 < j < len(grid) - 1:
        a, b, c = prof[j - 1], prof[j], prof[j + 1]
        den = a - 2 * b + c
        return float(grid[j] + (0.5 * (a - c) / den * h if den < 0 else 0.0))
    return float(grid[j])


def streak_sigma_px(config: dict, px_per_m: float) -> float:
    """The sd (px) of one sub-ray's streak at the resolution the beam is measured at: the
    renderer's gather kernel ((1 - d^2/r^2) within ``render.kernel_radius`` r: sd r / sqrt(5)) and
    the beam's own width on the image, ``extract.beam_sigma_px`` (the scale at which a ridge is
    the beam and not one of its sub-rays' streaks), added in quadrature."""
    from .settings import extract_config
    r = float((config.get("render") or {}).get("kernel_radius", 5e-4)) * float(px_per_m)
    s = float(extract_config(config.get("extract"))["beam_sigma_px"])
    return float(np.sqrt(r * r / 5.0 + s * s))


class Bundle(NamedTuple):
    """The beam's image from its sub-rays (:func:`bundle_centre`, :func:`beam_image`): the ridge
    (N, 2) px, the bundle's half extent across it (N,) px, where it is ``clear`` of the part of the
    beam that went on and of the turns (N,) bool, ``crowd`` (N,) px: how far across the ridge the
    nearest other streak of the beam that stands out beside the beam's lies (inf where there is
    none; :func:`_nearest_streak`), ``end`` (N, 2): at the two rows where the ridge jumps from one streak to
    another (:func:`beam_image`), the unit vector out of the stretch each ends, zero elsewhere (and
    all zero from :func:`bundle_centre`), and ``tip``: the rows where the beam's streak ends into
    the bottom glass (:func:`tip_rows`)."""

    ridge: np.ndarray
    half: np.ndarray
    clear: np.ndarray
    crowd: np.ndarray
    end: np.ndarray
    #: (N,) bool: the rows of a bounce tip, from where the ridge's own sub-rays leave the view
    #: (into the bottom glass) to the end of the stretch, shorter than MIN_PIECE_PX
    #: (:func:`tip_rows`); None (no tip) from :func:`bundle_centre`
    tip: np.ndarray | None = None


def _nearest_streak(v: np.ndarray, w: np.ndarray, c: float, sigma_px: float, share: float,
                    reach: float) -> float:
    """Offset from ``c`` (the beam's ridge) of the nearest other streak the sub-rays seen here
    make (``v`` their offsets, NaN where not seen; ``w`` their powers): another peak of their
    summed streak profiles (each a Gaussian of sd ``sigma_px``) within ``reach`` that rises above
    the lowest level between it and the beam's peak by at least ``share`` of the beam's peak; inf
    when there is none.  A peak that stands out, not a group of sub-rays: a fan of a hundred
    sub-rays samples a spread beam as a few sub-rays here and there (bumps on its tail), which a
    continuous beam's image does not show as streaks."""
    if not np.isfinite(c):
        return np.inf
    near = np.isfinite(v) & (np.abs(v - c) <= reach + 3.0 * sigma_px)
    if not near.any():
        return np.inf
    h = 0.25
    grid = c + np.arange(-reach, reach + h, h)
    prof = np.exp(-0.5 * ((grid[:, None] - v[None, near]) / sigma_px) ** 2) @ w[near]
    peaks = np.flatnonzero((prof[1:-1] >= prof[:-2]) & (prof[1:-1] > prof[2:])) + 1
    if len(peaks) < 2:
        return np.inf
    own = peaks[np.argmin(np.abs(grid[peaks] - c))]
    best = np.inf
    for p in peaks[peaks != own]:
        valley = float(prof[min(p, own):max(p, own) + 1].min())
        if prof[p] - valley >= share * prof[own]:
            best = min(best, abs(float(grid[p]) - c))
    return best


def _cos_slope(xs: np.ndarray, v: np.ndarray, jump: float) -> np.ndarray:
    """Cosine of the curve ``v(xs)``'s angle to the chord, along each run of rows without a gap or
    a step over ``jump`` (1 on single rows)."""
    out = np.ones(len(xs))
    fin = np.flatnonzero(np.isfinite(v))
    cut = (np.diff(fin) > 1) | (np.abs(np.diff(v[fin])) > jump)
    for run in np.split(fin, np.flatnonzero(cut) + 1):
        if len(run) >= 2:
            out[run] = 1.0 / np.sqrt(1.0 + np.gradient(v[run], xs[run]) ** 2)
    return out


def bundle_centre(curves: list[np.ndarray], weights: np.ndarray, central: np.ndarray, sigma_px: float,
                  split_px: float = 3.0, min_share: float = 0.1, part_px: float = 10.0, step_px: float = 0.5,
                  gap_px: float = 5.0, clear_px: float = 0.0, crowd_share: float = 0.25,
                  crowd_px: float = 20.0) -> Bundle | None:
    """The beam's image from its projected sub-rays: the ridge of the bundle that bends with the
    central ray, following its brightest part wherever it spreads again.

    Parameters
    ----------
    curves : list of (M_k, 2) arrays
        The sub-rays' image curves (px, beam order; points the camera cannot see left out).
    weights : (K,) array
        Their shares of the laser's power.
    central : (M, 2) array
        The central ray's curve; the beam's direction across the image is its chord (a curve is
        read as one crossing per position along it, up to where it turns back).
    sigma_px : float
        The sd (px) of one sub-ray's streak (:func:`streak_sigma_px`).
    split_px : float
        Sub-rays farther apart than this across the beam belong to two streaks.
    min_share, part_px : float
        The beam's width parts (bent and straight) where two streaks each with at least
        ``min_share`` of its power lie ``part_px`` apart.
    step_px, gap_px : float
        Spacing of the returned points along the beam; a curve's step longer than ``gap_px`` is
        a stretch the camera does not see.
    clear_px : float
        The ridge is ``clear`` where the main streak of the part left out at the first parting
        (the part that goes on) is farther than this: elsewhere the image cannot tell the two
        parts apart (where they part, and where the bent part turns back into it).
    crowd_share, crowd_px : float
        Another streak the image shows beside the beam's (``crowd``): a peak of all the seen
        sub-rays' summed streak profiles within ``crowd_px`` of the ridge that stands
        ``crowd_share`` of the beam's peak above the valley between them (:func:`_nearest_streak`).

    Returns
    -------
    Bundle or None
        ``ridge`` (N, 2) px, NaN rows where no sub-ray of the bundle is seen (the bottom glass):
        the peak of the bundle's summed streak profiles (:func:`_ridge`); the bundle's half
        extent across the beam (N,) px; ``clear`` (N,) bool; ``crowd`` (N,) px; None when the
        central curve is a single point or no sub-ray is seen.

    Notes
    -----
    The bundle starts as the whole beam.  Where it first parts (``min_share``, ``part_px``), the
    beam is the part nearest the central ray (the part that bends with it: the branch the
    forward model and the fit follow); wherever it parts again (the bent part spreads into
    streaks at each turn) the most powerful part goes on, the rest is left out.  Between
    partings the ridge is that of the bundle's most powerful streak.
    """
    central = np.asarray(central, float)
    if len(central) < 2:
        return None
    axis = central[-1] - central[0]
    if not np.hypot(*axis) > 0:
        return None
    axis = axis / np.hypot(*axis)
    perp = np.array([-axis[1], axis[0]])
    if not any(len(c) for c in curves):
        return None
    lo = min(float(np.min(c @ axis)) for c in curves if len(c))
    hi = max(float(np.max(c @ axis)) for c in curves if len(c))
    xs = np.arange(lo, hi + step_px, step_px)
    V = []
    for c in curves:
        V.append(_as_function(c, xs, axis, gap_px) if len(c) >= 2 else np.full(len(xs), np.nan))
    V = np.array(V)
    vc = _as_function(central, xs, axis, gap_px)
    w = np.asarray(weights, float)
    start = np.flatnonzero(np.isfinite(vc))
    if not len(start):
        return None
    i0 = int(start[0])
    member = np.ones(len(V), bool)
    centre = np.full(len(xs), np.nan)
    half = np.full(len(xs), np.nan)
    parted = False
    last = np.nan
    other = np.zeros(0, int)
    clear = np.ones(len(xs), bool)
    crowd = np.full(len(xs), np.inf)
    for i in range(i0, len(xs)):
        seen = member & np.isfinite(V[:, i])
        if not seen.any():
            continue
        k = np.flatnonzero(seen)
        order = k[np.argsort(V[k, i])]
        groups = np.split(order, np.flatnonzero(np.diff(V[order, i]) > split_px) + 1)
        total = w[k].sum()
        # the bundle parts where two streaks, each with min_share of its power, lie part_px
        # apart: sub-rays that merely fan out at its edge, or streaks that touch again, do not
        parts = [g for g in groups if w[g].sum() >= min_share * total]
        apart = len(parts) > 1 and min(float(V[b[0], i] - V[a[-1], i])
                                       for a, b in zip(parts[:-1], parts[1:], strict=True)) > part_px
        # where the central curve has no point (a long chord), the ridge's last position stands in
        ref = vc[i] if np.isfinite(vc[i]) else last
        if not parted and len(groups) > 1 and np.isfinite(ref):
            # while it parts: the streak nearest the central ray (the ridge does not flip to the
            # other part and back where the bent part frays into streaks of a few sub-rays)
            c = _ridge(V[k, i], w[k], sigma_px, near=ref)
            best = min(groups, key=lambda g: float(np.min(np.abs(V[g, i] - c))))
            if apart:  # the beam is the bent part from here on, whatever is not seen here too
                best = min(parts, key=lambda g: float(np.min(np.abs(V[g, i] - c))))
                parted = True
                member[:] = False
                member[best] = True
                other = np.setdiff1d(k, best)
        else:
            best = max(groups, key=lambda g: w[g].sum())
            c = None
            if apart:  # the rest is no longer the beam
                member[np.setdiff1d(k, best)] = False
        vb, wb = V[best, i], w[best]
        centre[i] = last = c if c is not None and not parted else _ridge(vb, wb, sigma_px)
        half[i] = 0.5 * float(vb.max() - vb.min())
        # not clear while it parts, nor where the other part's main streak (the part that went
        # on; its sub-rays that bend later only cross the beam) is within clear_px
        near = False
        ko = other[np.isfinite(V[other, i])]
        if len(ko):
            oo = ko[np.argsort(V[ko, i])]
            go = max(np.split(oo, np.flatnonzero(np.diff(V[oo, i]) > split_px) + 1), key=lambda g: w[g].sum())
            near = bool(np.min(np.abs(V[go, i] - centre[i])) <= clear_px)
        clear[i] = (parted or len(parts) < 2) and not near
        crowd[i] = _nearest_streak(V[:, i], w, centre[i], sigma_px, crowd_share, crowd_px)
    # a run of a few columns off its neighbours on both sides is the ridge touching another
    # streak for a moment (a part with no peak of its own there), not the beam going there
    fin = np.flatnonzero(np.isfinite(centre))
    jump = np.flatnonzero(np.abs(np.diff(centre[fin])) > split_px)
    runs = np.split(fin, jump + 1)
    for a in range(1, len(runs) - 1):
        r = runs[a]
        if len(r) * step_px <= 2.0 and abs(centre[runs[a - 1][-1]] - centre[runs[a + 1][0]]) <= split_px:
            centre[r] = np.nan
    keep = np.isfinite(centre)
    # keep the NaN rows that separate seen stretches (the gaps), drop the ends
    idx = np.flatnonzero(keep)
    if not len(idx):
        return None
    sl = slice(idx[0], idx[-1] + 1)
    xs, centre, half, clear, crowd = xs[sl], centre[sl], half[sl], clear[sl], crowd[sl]
    pts = xs[:, None] * axis[None, :] + centre[:, None] * perp[None, :]
    # the offsets were measured across the chord: across the ridge they are shorter by its slope
    return Bundle(pts, half, clear, crowd * _cos_slope(xs, centre, split_px), np.zeros((len(xs), 2)))


def _scale_px_per_m(curves: list[np.ndarray], fan: Fan, axis: np.ndarray, gap_px: float) -> float | None:
    """Image scale across the beam where its sub-rays first are all seen: the slope of their
    offsets across the beam (px) against their heights (m), before the liquid bends them apart."""
    seen = np.array([len(c) >= 2 for c in curves])
    if seen.sum() < 2:
        return None
    lo = min(float(np.min(c @ axis)) for c, ok in zip(curves, seen, strict=True) if ok)
    xs = lo + np.arange(0.0, 20.0, 0.5)
    V = np.array([_as_function(c, xs, axis, gap_px) if ok else np.full(len(xs), np.nan)
                  for c, ok in zip(curves, seen, strict=True)])
    n = np.sum(np.isfinite(V), axis=0)
    v = V[:, int(np.argmax(n))]
    ok = np.isfinite(v)
    if ok.sum() < 2 or np.ptp(fan.dz[ok]) <= 0:
        return None
    # the tilts have not moved the sub-rays yet: the offset is the height's, seen at this scale
    slope = np.polyfit(fan.dz[ok], v[ok], 1)[0]
    return abs(float(slope)) if np.isfinite(slope) and slope != 0 else None


def beam_image(model, theta: dict, photo: int, config: dict, fan: Fan | None = None,
               gap_px: float = 5.0, crowding: bool = False):
    """The beam's image as extraction should find it (:func:`bundle_centre`) for the forward
    model's parameters ``theta`` and photo: the ridge (N, 2) px in beam order, stretches the
    camera does not see left out (a jump over ``gap_px`` between consecutive rows), the
    bundle's half extent across it (N,) px and where it is ``clear`` (N,) bool: farther than two
    FWHM of the beam (``extract.beam_sigma_px``) from the part of the beam that went on, on a
    stretch of the ridge at least MIN_PIECE_PX long.  With ``crowding`` the :class:`Bundle`,
    which also says how far the nearest other streak of the beam lies (``crowd``) and where the
    ridge jumps between streaks (``end``): what the image cannot localise.

    ``fan`` defaults to the renderer's own sub-rays (``render.sub_rays``, ``render.seed``:
    :func:`sub_ray_nodes`), so that on a render the prediction is that render's streaks.  None
    when the laser has no width or the central curve does not reach the image.
    """
    if fan is None:
        r = config.get("render") or {}
        fan = sub_ray_nodes(config["laser"], int(r.get("sub_rays", 96)), int(r.get("seed", 0)))
    central = np.asarray(model(theta, photo), float)
    if len(central) < 2 or np.ptp(fan.dz) <= 0:
        return None
    curves = fan_curves(model, theta, photo, fan)
    axis = central[-1] - central[0]
    axis = axis / np.hypot(*axis)
    scale = _scale_px_per_m(curves, fan, axis, gap_px)
    if scale is None:
        return None
    from .settings import extract_config
    sigma = streak_sigma_px(config, scale)
    # two FWHM of the beam: where the parts are nearer, the image does not tell them apart
    clear_px = 2.0 * 2.3548 * float(extract_config(config.get("extract"))["beam_sigma_px"])
    out = bundle_centre(curves, fan.weight, central, sigma, gap_px=gap_px, clear_px=clear_px)
    if out is None:
        return None
    ok = np.isfinite(out.ridge[:, 0])
    pts, half, clear, crowd, _ = (a[ok] for a in out[:5])
    # stretches of the ridge shorter than MIN_PIECE_PX between its jumps are the turns and
    # bounces, where the bent part's streaks cross and swap: not clear which one is the beam
    step = np.hypot(*np.diff(pts, axis=0).T)
    brk = np.flatnonzero(step > 3.0)
    for run in np.split(np.arange(len(pts)), brk + 1):
        if len(run) < 2 or np.hypot(*np.diff(pts[run], axis=0).T).sum() < MIN_PIECE_PX:
            clear[run] = False
    if not crowding:
        return pts, half, clear
    # where the ridge jumps between streaks with no stretch unseen between (not the bottom
    # glass's gap), one streak ends (into the glass, or spread out) and another is the brightest
    tip = tip_rows(pts, leaving_share(curves, fan.weight, pts, axis, sigma, gap_px=gap_px), half, sigma)
    return Bundle(pts, half, clear, crowd, jump_ends(pts, np.diff(np.flatnonzero(ok)) == 1), tip)


def leaving_share(curves: list[np.ndarray], weights: np.ndarray, ridge: np.ndarray, axis: np.ndarray,
                  sigma_px: float, lag_px: float = 2.0, gap_px: float = 5.0) -> np.ndarray:
    """Per row of the ridge (N, 2) px: the share of the power of its own sub-rays (those within
    ``sigma_px``, one streak sd, of it across the beam ``axis``) that the camera no longer sees
    ``lag_px`` further along while their curves go on (they entered the bottom glass; a sub-ray
    whose curve ends there, at the image's border or the end wall, does not count)."""
    ridge = np.asarray(ridge, float)
    out = np.zeros(len(ridge))
    if not len(ridge):
        return out
    perp = np.array([-axis[1], axis[0]])
    xs, c = ridge @ axis, ridge @ perp
    w = np.asarray(weights, float)
    own = np.zeros(len(xs))
    gone = np.zeros(len(xs))
    for k, cu in enumerate(curves):
        if len(cu) < 2:
            continue
        v = _as_function(cu, np.r_[xs, xs + lag_px], axis, gap_px)
        now, later = v[:len(xs)], v[len(xs):]
        u = cu @ axis
        back = np.flatnonzero(np.diff(u) < 0)
        u_end = float(np.max(u[:back[0] + 1] if len(back) else u))
        mine = np.isfinite(now) & (np.abs(now - c) <= sigma_px)
        own += w[k] * mine
        gone += w[k] * (mine & ~np.isfinite(later) & (xs + lag_px < u_end))
    np.divide(gone, own, out=out, where=own > 0)
    return out


def tip_rows(pts: np.ndarray, leaving: np.ndarray, half: np.ndarray, sigma_px: float, share: float = 0.5,
             jump_px: float = 3.0, min_len: float = MIN_PIECE_PX) -> np.ndarray:
    """The rows of a ridge ``pts`` (N, 2) at the tip of a spread beam going into the glass.

    In each stretch between the ridge's jumps over ``jump_px``: from the first row where at least
    ``share`` of its own sub-rays' power leaves the view (``leaving``, :func:`leaving_share`),
    less than ``min_len`` of arc is left to the stretch's end and the bundle there is spread wider
    than a streak (its half extent ``half`` over the streak sd ``sigma_px``), to the stretch's
    end.  There the sub-rays go into the glass one after another over several px, the ridge
    slides onto those that dive later, and the glass cuts the profile across the beam on one side:
    the fit sees a truncated profile.  A bundle within one streak sd of its ridge (a smooth
    profile's beam, whose image is the blur's) ends at the glass in a step, which the extraction
    measures (``glow._beam_end``), its profile across whole up to there: no tip."""
    pts = np.asarray(pts, float)
    tip = np.zeros(len(pts), bool)
    if len(pts) < 2:
        return tip
    step = np.hypot(*np.diff(pts, axis=0).T)
    for run in np.split(np.arange(len(pts)), np.flatnonzero(step > jump_px) + 1):
        arc_left = np.r_[np.cumsum(step[run[:-1]][::-1])[::-1], 0.0]  # arc from each row to the run's end
        at = np.flatnonzero((np.asarray(leaving)[run] >= share) & (arc_left < min_len))
        if len(at) and np.asarray(half)[run[at[0]]] > sigma_px:
            tip[run[at[0]]:run[-1] + 1] = True
    return tip


def jump_ends(pts: np.ndarray, adjacent: np.ndarray, jump_px: float = 3.0,
              min_len: float = MIN_PIECE_PX) -> np.ndarray:
    """At the two rows of a ridge ``pts`` (N, 2) either side of each step over ``jump_px`` between
    rows that are ``adjacent`` (N - 1,) (no row unseen between them: a jump from one streak to
    another, not a gap of the view) and between two stretches at least ``min_len`` long (the
    beam before and after; a shorter one is a turn's, not clear anyway, or the last rows before
    the view ends), the unit vector out of the stretch that row ends; zero elsewhere.  A centre
    past the end of the streak it was on is on neither (:class:`Bundle`)."""
    pts = np.asarray(pts, float)
    end = np.zeros((len(pts), 2))
    if len(pts) < 2:
        return end
    step = np.hypot(*np.diff(pts, axis=0).T)
    brk = step > jump_px
    run = np.r_[0, np.cumsum(brk)]  # which stretch each row is on
    length = np.bincount(run[1:], weights=np.where(brk, 0.0, step), minlength=run[-1] + 1)
    for j in np.flatnonzero(brk & np.asarray(adjacent, bool)):
        if min(length[run[j]], length[run[j + 1]]) < min_len:
            continue
        for e, inner in ((j, j - 1), (j + 1, j + 2)):
            t = pts[e] - pts[inner]  # both stretches are long: the row inside is on the same one
            end[e] = t / max(float(np.hypot(*t)), 1e-12)
    return end

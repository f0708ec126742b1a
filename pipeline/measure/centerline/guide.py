"""Step 4c, the physics' word: the beam the forward model predicts (a fit's MAP curve, or the prior's
envelope before any fit) decides which segments belong to the beam, and the user's
``extract.keep`` / ``extract.drop`` regions override both.

A :class:`Guide` is a predicted centerline with an allowed distance along it: a tube.  From a fit
(``rrte extract --guide fit.json``) the tube is the beam's image at the MAP: the ridge of a fan of
sub-rays across the laser's width traced by :func:`pipeline.infer.forward.build_forward_model`
(:mod:`.fan`; on a smooth profile it is the central ray's curve to ~0.03 px) with the spread of the curves drawn from the
fit's Laplace covariance; from the prior (:func:`guide_from_prior`) it is the curve at the config's
values with the spread of curves drawn from ``fit.parameters``' priors.  The allowed distance at
each point is ``extract.guide_min_px + extract.guide_sigmas * sd`` with ``sd`` the RMS distance of
the drawn curves from the reference there.  A live segment is cut to its longest run of points
inside the tube; what is left outside is rejected with the reason (how far off, what was allowed).
The fan's whole prediction stays with the guide: where it says the image cannot localise the beam
(its streaks cross or crowd it, :meth:`Guide.unresolved`) the measured centres are flagged.
"""

from __future__ import annotations

import json
import os
import dataclasses
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ...errors import InputError
from .fan import Bundle
from .result import Candidate
from .ridges import _arc


@dataclass
class Guide:
    """A predicted beam: ``curve`` (M, 2) px in beam order, the RMS spread ``sd`` (M,) px of the
    drawn curves about it, ``source`` (for messages: "fit MAP", "prior"), ``photo`` (which
    photo's time the prediction is for, :func:`photo_setup`) and ``image``, the fan's prediction
    of the beam's image the curve was cut from (:class:`.fan.Bundle`, all its rows: what the
    image cannot localise, :meth:`unresolved`; None for a central ray's curve)."""

    curve: np.ndarray
    sd: np.ndarray
    source: str
    photo: str = ""
    image: Bundle | None = None

    def unresolved(self, pts: np.ndarray, half_window: np.ndarray) -> np.ndarray:
        """Where the guide predicts that the image cannot localise the beam.

        Parameters
        ----------
        pts : (N, 2) array
            Fitted centres, px.
        half_window : (N,) array
            Half width across the beam of each fit's window of pixels, px.

        Returns
        -------
        (N,) bool array
            True where the fan's row nearest the point (:class:`.fan.Bundle`) is not ``clear``
            (the bent part within two FWHM of the part that went on, a turn's short stretches
            between the ridge's jumps), where it is a bounce tip (``tip``: the spread beam's streak
            goes into the glass, which cuts the profile; :func:`.fan.tip_rows`), where the point
            lies past the end of a stretch from which the ridge jumps to another streak, or where
            another streak of the beam stands out inside the window or nearer the point than the
            beam's own ridge.  All False without the fan's prediction; a smooth profile's fan is
            one streak, clear, without jumps, crowding or tips, so nothing is flagged.
        """
        pts = np.asarray(pts, float)
        out = np.zeros(len(pts), bool)
        img = self.image
        if img is None or not len(img.ridge) or not len(pts):
            return out
        from scipy.spatial import cKDTree
        d, j = cKDTree(img.ridge).query(pts)
        crowd = img.crowd[j]
        past = np.einsum("ij,ij->i", pts - img.ridge[j], img.end[j]) > 0.0
        tip = img.tip[j] if img.tip is not None else np.zeros(len(pts), bool)
        return ~img.clear[j] | tip | past | (crowd <= np.asarray(half_window, float)) | (d >= 0.5 * crowd)

    def tolerance(self, cfg: dict) -> np.ndarray:
        """Allowed distance (px) from the curve at each of its points."""
        return float(cfg["guide_min_px"]) + float(cfg["guide_sigmas"]) * self.sd

    def locate(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Distance of ``pts`` to the curve, the arc length of their feet along it and the index of
        the curve point nearest each foot.  The curve's visible pieces are measured apart: the
        chord across a stretch the camera cannot see (the bottom glass) is no part of the beam."""
        from ...workflow.synthetic_beam import distance_to_polyline
        pts = np.asarray(pts, float)
        arc = _arc(self.curve)
        d = np.full(len(pts), np.inf)
        s = np.zeros(len(pts))
        start = 0
        for pc in _pieces(self.curve):
            if len(pc) >= 2:
                dd, ss = distance_to_polyline(pts, pc)
                better = dd < d
                d[better], s[better] = dd[better], ss[better] + arc[start]
            start += len(pc)
        if not np.isfinite(d).any():  # a curve of single points: the nearest one
            dd = np.hypot(*(pts[:, None, :] - self.curve[None, :, :]).transpose(2, 0, 1))
            d, s = dd.min(axis=1), arc[np.argmin(dd, axis=1)]
        idx = np.clip(np.searchsorted(arc, s), 0, len(arc) - 1)
        return d, s, idx

    def piece_at(self, s: float) -> int:
        """Which visible piece of the curve (0 first, split as :meth:`locate` splits it) holds the
        foot at arc length ``s``: segments on two pieces lie either side of the bottom glass."""
        arc = _arc(self.curve)
        starts = np.cumsum([0] + [len(pc) for pc in _pieces(self.curve)])[:-1]
        return int(np.searchsorted(arc[starts], s, side="right")) - 1


def _pieces(curve: np.ndarray) -> list[np.ndarray]:
    """Split a predicted curve where it leaves the view: a step over four times the median (the
    forward model's points are ~1 mm apart and it drops those the camera cannot see)."""
    if len(curve) < 2:
        return [curve]
    step = np.hypot(*np.diff(curve, axis=0).T)
    brk = np.nonzero(step > max(5.0, 4.0 * float(np.median(step))))[0]
    return [p for p in np.split(curve, brk + 1) if len(p)]


def _spread(ref: np.ndarray, draws: list[np.ndarray]) -> np.ndarray:
    """RMS over the drawn curves of each reference point's distance to the nearest drawn curve."""
    from ...workflow.synthetic_beam import distance_to_polyline
    if not draws:
        return np.zeros(len(ref))
    d2 = np.zeros(len(ref))
    for c in draws:
        d = np.full(len(ref), np.inf)
        for pc in _pieces(c):
            if len(pc) >= 2:
                d = np.minimum(d, distance_to_polyline(ref, pc)[0])
        d2 += np.where(np.isfinite(d), d, 0.0) ** 2
    return np.sqrt(d2 / len(draws))


def photo_setup(config: dict, photo: int | None = None, capture_time=None,
                pose: dict | None = None) -> tuple[dict, int, str]:
    """The config the guide's forward model is built from for this photo, the photo's index in it
    and a note saying which time was used.

    The photo's elapsed time is ``fit.times[photo]`` when ``photo`` is given; otherwise, when the
    photo has a ``capture_time`` and the config a ``fit.start_time``, the capture time less the
    start time (a series fit's MAP curve is then evaluated at each photo's own time, as ``rrte
    fit`` reads the photos' times); otherwise the first of ``fit.times``.  ``pose`` (``rvec``,
    ``tvec``: the pose ``rrte extract`` solved from this photo's markers, ``camera.pose:
    markers``) is the camera of the prediction; with its ``covariance`` the curves drawn for the
    spread draw the pose too (:func:`_with_pose_draws`).
    """
    import datetime as _dt
    fs = dict(config.get("fit") or {})
    cfg = {**config, "fit": fs}
    if pose is not None:
        entry = {"rvec": list(map(float, pose["rvec"])), "tvec": list(map(float, pose["tvec"]))}
        if pose.get("covariance") is not None:  # the drawn curves then carry the pose's uncertainty
            entry["covariance"] = np.asarray(pose["covariance"], float).tolist()
        fs["camera_poses"] = [entry]
    if photo is not None:
        return cfg, int(photo), f"photo {int(photo)} of fit.times"
    start = fs.get("start_time")
    if capture_time is not None and start:
        try:
            t0 = _dt.datetime.fromisoformat(str(start))
        except ValueError:
            raise InputError(f"fit.start_time = {start!r} is not an ISO 8601 date-time (e.g. 2024-03-01T09:00:00).") from None
        tc = capture_time if isinstance(capture_time, _dt.datetime) else _dt.datetime.fromisoformat(str(capture_time))
        if (tc.tzinfo is None) != (t0.tzinfo is None):  # one of them local time: compare the wall clocks
            tc, t0 = tc.replace(tzinfo=None), t0.replace(tzinfo=None)
        t = (tc - t0).total_seconds()
        if t <= 0:
            raise InputError(f"the photo was captured at {tc.isoformat()}, not after fit.start_time = {start}.")
        fs["times"] = [t]
        return cfg, 0, f"t = {t:.0f} s (capture time - fit.start_time)"
    return cfg, 0, "photo 0 of fit.times"


def _with_pose_draws(cfg: dict, thetas: list[dict], seed: int) -> list[dict]:
    """The drawn parameter sets (all but the first, the reference) with the marker pose drawn
    from its covariance: the forward model's ``camera_pose_0..5``, N(0, 1) along its principal
    axes, when the photo's pose carries a covariance (two small markers fix the pose's tilt to a
    few hundredths of a radian only: tens of pixels on the far side of the tank)."""
    poses = (cfg.get("fit") or {}).get("camera_poses") or []
    if (cfg.get("camera") or {}).get("pose") != "markers" or not poses or poses[0].get("covariance") is None:
        return thetas
    from ...infer.forward import CAMERA_POSE
    rng = np.random.default_rng(seed + 1)
    return thetas[:1] + [{**th, **dict(zip(CAMERA_POSE, map(float, rng.standard_normal(len(CAMERA_POSE)))))}
                         for th in thetas[1:]]


def _curves(config: dict, thetas: list[dict], photo: int) -> tuple[object, list[np.ndarray]]:
    """The forward model of ``config`` and its central-ray curves at ``thetas`` for this photo (a
    draw the model does not accept is left out)."""
    from ...infer.forward import build_forward_model
    fm = build_forward_model(config)
    if not 0 <= photo < len(fm.times):
        raise InputError(f"--guide-photo {photo}: the config's fit.times has {len(fm.times)} photos.")
    out = []
    for th in thetas:
        try:
            out.append(np.asarray(fm(th, photo), float))
        except InputError:
            continue  # a draw outside what the model accepts (e.g. a laser outside the scene)
    return fm, out


def _beam_guide(fm, config: dict, theta: dict, photo: int, curves: list[np.ndarray]) -> dict:
    """The guide's ``curve`` and spread ``sd``: the beam's image predicted from a fan of sub-rays
    across the laser's width (:func:`pipeline.measure.centerline.fan.beam_image`: on a sharp
    profile the bent part of the beam is not where its central ray is), with the spread of the
    drawn central curves about the reference one, carried over along the beam's direction, and the
    fan's whole prediction (``image``).  The central ray's curve where the fan cannot be made (a
    laser without width)."""
    from . import fan
    ref = curves[0]
    sd = _spread(ref, curves[1:])
    try:
        img = fan.beam_image(fm, theta, photo, config, fan=fan.guide_fan(config), crowding=True)
    except (InputError, ValueError):  # a sub-ray the model does not accept: the central ray's curve
        img = None
    if img is None or int(np.sum(img.clear)) < 2:
        return {"curve": ref, "sd": sd}
    # where the bent part of a split beam runs into the part that went on, or its streaks cross
    # at a turn, the image cannot tell which is the beam: no tube there (a gap of the curve, as
    # the bottom glass's jump is)
    pts = img.ridge[img.clear]
    axis = (ref[-1] - ref[0]) / np.hypot(*(ref[-1] - ref[0]))
    u = ref @ axis
    order = np.argsort(u)
    return {"curve": pts, "sd": np.interp(pts @ axis, u[order], sd[order]), "image": img}


def guide_from_fit(config: dict, fit_path: str | os.PathLike, photo: int | None = None, n_draws: int = 24,
                   seed: int = 0, capture_time=None, pose: dict | None = None) -> Guide:
    """The MAP curve of ``rrte fit``'s result ``fit_path`` for this photo (its index ``photo`` in
    ``fit.times``, or its capture time and pose: :func:`photo_setup`) and the spread of curves
    drawn from the fit's Laplace covariance (none when the fit has no covariance: the tube is
    ``guide_min_px`` wide)."""
    from ...infer.priors import ParameterSet
    path = Path(fit_path)
    try:
        fit = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: cannot read the fit result ({exc}).") from None
    point = fit.get("estimates") or fit.get("last_point") if isinstance(fit, dict) else None
    if not isinstance(point, dict) or not point:
        raise InputError(f"{path}: has no 'estimates' or 'last_point'; is it the JSON of rrte fit?")
    fs = config.get("fit") or {}
    if not fs.get("parameters"):
        raise InputError(f"{path}: the config has no fit.parameters to read the fit's parameters with.")
    params = ParameterSet.from_config(fs["parameters"])
    fixed = {p.name: float(p.fixed) for p in params.parameters if p.fixed is not None}
    theta_map = {**fixed, **{k: float(v) for k, v in point.items() if v is not None}}
    thetas = [theta_map]
    cov = fit.get("laplace_cov")
    if cov is not None:
        C = np.asarray(cov, float)
        if C.shape == (params.ndim, params.ndim):
            rng = np.random.default_rng(seed)
            x0 = params.from_dict(theta_map)
            L = np.linalg.cholesky(C + 1e-15 * np.eye(len(C)))
            for z in rng.standard_normal((n_draws, params.ndim)):
                x = np.clip(x0 + L @ z, params.lower, params.upper)
                thetas.append({**fixed, **params.to_dict(x)})
    cfg, k, note = photo_setup(config, photo, capture_time, pose)
    fm, curves = _curves(cfg, _with_pose_draws(cfg, thetas, seed), k)
    if not curves or len(curves[0]) < 2:
        raise InputError(f"{path}: the fit's MAP curve does not reach the image.")
    return Guide(source="fit MAP", photo=note, **_beam_guide(fm, cfg, thetas[0], k, curves))


def guide_from_prior(config: dict, photo: int | None = None, n_draws: int = 24, seed: int = 0,
                     capture_time=None, pose: dict | None = None) -> Guide | None:
    """The curve at the config's values and the spread of curves drawn from ``fit.parameters``'
    priors for this photo (:func:`photo_setup`); None when the config has no ``fit.parameters``
    or the forward model cannot be built for it (no camera in front of the tank, a medium model
    it cannot fit)."""
    from ...infer.priors import ParameterSet
    fs = config.get("fit") or {}
    if not fs.get("parameters"):
        return None
    cfg, k, note = photo_setup(config, photo, capture_time, pose)
    try:
        params = ParameterSet.from_config(fs["parameters"])
        fixed = {p.name: float(p.fixed) for p in params.parameters if p.fixed is not None}
        thetas = [dict(fixed)] + [{**fixed, **params.to_dict(x)}
                                  for x in params.sample_prior(n_draws, np.random.default_rng(seed))]
        fm, curves = _curves(cfg, _with_pose_draws(cfg, thetas, seed), k)
    except (InputError, KeyError, TypeError, ValueError):
        return None
    if not curves or len(curves[0]) < 2:
        return None
    return Guide(source="prior", photo=note, **_beam_guide(fm, cfg, thetas[0], k, curves))


def _runs_of(ok: np.ndarray) -> list[tuple[int, int]]:
    """``(start, stop)`` of every maximal run of True in ``ok``."""
    edges = np.diff(np.concatenate([[0], np.asarray(ok, np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()))


def apply_guide(candidates: list[Candidate], live: list[int], guide: Guide, cfg: dict,
                min_len: float) -> tuple[list[int], bool, dict[str, int]]:
    """Keep the live segments inside the guide's tube, each cut to its runs of points inside that
    are at least ``min_len`` long; the rest get the reason.  A segment with several such runs (a
    ridge that stays connected through a turn of the beam, leaving the tube between two legs) is
    split: each run is a live segment (appended to ``candidates``), not only the longest, so no
    leg of the beam is lost with its neighbour.  Segments the user kept (``extract.keep``) stay as
    they are.  Returns the live indices left, whether a kept segment lies mostly outside the tube
    (the guide is then wrong here: the path is linked from the image alone) and what the guide took
    away: ``rejected_segments`` (whole segments) and ``rejected_points`` (their ridge points plus
    those cut off kept segments), which the sidecar's ``info`` and the report state."""
    tol = guide.tolerance(cfg)
    out = []
    overruled = False
    counts = {"rejected_segments": 0, "rejected_points": 0}
    for i in live:
        c = candidates[i]
        d, _, idx = guide.locate(c.points)
        inside = d <= tol[idx]
        if c.kept:
            overruled |= bool(np.mean(inside) < 0.5)
            out.append(i)
            continue
        runs = [(a, b) for a, b in _runs_of(inside) if b - a >= 2 and float(_arc(c.points[a:b])[-1]) >= min_len]
        if runs:
            counts["rejected_points"] += len(c.points) - sum(b - a for a, b in runs)
            pts = c.points
            for j, (a, b) in enumerate(runs):
                piece = c if j == 0 else dataclasses.replace(c)
                piece.points = pts[a:b]
                piece.length = float(_arc(piece.points)[-1])
                if j == 0:
                    out.append(i)
                else:
                    candidates.append(piece)
                    out.append(len(candidates) - 1)
            continue
        k = int(np.argmin(d - tol[idx]))
        c.reason = (f"off the predicted beam ({guide.source}): {float(np.median(d)):.1f} px from it, "
                    f"{float(tol[idx[k]]):.1f} px allowed")
        counts["rejected_segments"] += 1
        counts["rejected_points"] += len(c.points)
    return out, overruled, counts


def _region_masks(polys, shape: tuple[int, int]) -> np.ndarray | None:
    if not polys:
        return None
    m = np.zeros(shape, np.uint8)
    for p in polys:
        cv2.fillPoly(m, [np.round(np.asarray(p, float)).astype(np.int32)], 1)
    return m > 0


def apply_regions(candidates: list[Candidate], live: list[int], cfg: dict, shape: tuple[int, int]) -> list[int]:
    """The user's override: a segment with most of its points in an ``extract.drop`` polygon is
    rejected ("dropped by extract.drop"); one with most of its points in an ``extract.keep``
    polygon is live and ``kept`` whatever the distractor rules said (and the guide will say).
    Returns the live indices."""
    H, W = shape
    keep = _region_masks(cfg.get("keep"), shape)
    drop = _region_masks(cfg.get("drop"), shape)
    if keep is None and drop is None:
        return live

    def share(c, m):
        ix = np.clip(np.round(c.points[:, 0]).astype(int), 0, W - 1)
        iy = np.clip(np.round(c.points[:, 1]).astype(int), 0, H - 1)
        return float(np.mean(m[iy, ix])) if len(ix) else 0.0

    out = []
    for i, c in enumerate(candidates):
        if drop is not None and share(c, drop) > 0.5:
            c.reason = "dropped by extract.drop"
        elif keep is not None and share(c, keep) > 0.5 and c.reason != "short":
            c.reason, c.kept = "", True
        if not c.reason:
            out.append(i)
    return out

"""Where the beam's IMAGE is centred, relative to the central ray the forward model projects (issue 17).

The forward model (:mod:`pipeline.infer.forward`) predicts the image of the laser's central ray.
The extraction measures the centre of a Gaussian fitted across the beam's image. Where the beam is
narrow the two agree; where it widens (a diverging beam refracted by the gradient, lab_series photo 0:
fitted width 1.8-2.9 px) the light is not spread symmetrically about the central ray and the image's
centre lies up to ~0.1 px off it, which moved the series fit's D by +0.5 % (docs/reliability.md).

This module predicts, at a fit's MAP, where the extractor puts that centre in the photo: the beam's
image in a band of whole pixels around the centerline, exposed, clipped, mosaiced, noisy and
JPEG-compressed as the photo was, measured by the extractor's own profile fit at the CSV's points
(:mod:`pipeline.infer.photo_offset`), and returns that centre's signed offset from the MAP central
ray along the normal. (The clean, unclipped radiance sampled along the normal, which it replaces,
missed what clipping and JPEG 70 do to a ~1 px beam: docs/camera.md section 4.) The
fit subtracts it from the points (:func:`corrected_points`) and fits again; sample and report read
the offsets from fit.json and apply the same correction. The prediction is only as good as the
renderer's beam model (``render.sub_rays``, ``render.kernel_radius``, ``laser.beam_radius`` and
``laser.divergence`` of the config): docs/physics.md; and the photo's camera stage as the config's
``photo`` section describes it.
"""

from __future__ import annotations

import copy
import math
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from ..errors import InputError

def centerline_geometry(path: str | Path) -> dict[str, np.ndarray]:
    """Seen and undistorted points, normals, widths, amplitudes, flags and arc length of a centerline
    CSV's measurement rows (and the CSV's ``path``, whose sidecar says what the photo was): the
    rows :func:`pipeline.infer.fit.read_centerline_csv` keeps, in its order."""
    from .fit import FLAG_INVALID

    c = np.genfromtxt(path, delimiter=",", names=True, comments="#")
    need = ("s_px", "x_px", "y_px", "x_undist_px", "y_undist_px", "normal_x", "normal_y", "width_px", "intensity",
            "flags")
    missing = [n for n in need if n not in (c.dtype.names or ())]
    if missing:
        raise InputError(f"{path}: fit.image_offsets needs column '{missing[0]}' (rrte extract writes it); "
                         "or set fit.image_offsets: false.")
    c = np.atleast_1d(c)
    fl = c["flags"]
    keep = ~(np.isfinite(fl) & ((np.nan_to_num(fl).astype(np.int64) & FLAG_INVALID) != 0))
    c = c[keep]
    nrm = np.column_stack((c["normal_x"], c["normal_y"]))
    return {"s": c["s_px"], "seen": np.column_stack((c["x_px"], c["y_px"])),
            "undist": np.column_stack((c["x_undist_px"], c["y_undist_px"])),
            "normal": nrm / np.linalg.norm(nrm, axis=1, keepdims=True), "width": c["width_px"],
            "intensity": c["intensity"], "flags": c["flags"], "path": str(path)}


def model_render_config(cfg: dict, theta: Mapping[str, float], k: int, fm_seen, sub_rays: int | None = None):
    """The render config and camera of the photo model (:mod:`pipeline.infer.photo_offset`) for
    photo k at ``theta``: :func:`pipeline.workflow.report.render_config` with the config's
    ``render.sub_rays`` (or ``sub_rays``), ``kernel_radius``, ``photon_spacing``, ``seed`` and
    ``pixel_filter``, and the camera the renderer uses for it (with the fitted camera offsets).

    Parameters
    ----------
    cfg : dict
        The experiment config as the fit used it.
    theta : mapping
        The parameter values (fixed ones included).
    k : int
        The photo.
    fm_seen : ForwardModel
        The forward model in seen coordinates (its camera and photo times).
    sub_rays : int, optional
        Laser sub-rays in place of the config's.

    Returns
    -------
    cfg_k : dict
        The render config.
    cam_k : Camera
        The camera the renderer uses for ``cfg_k``.
    """
    from ..optics.camera import camera_from_config
    from ..workflow.report import render_config

    cam = fm_seen.camera_at(theta, k)
    r = cfg["render"]
    cfg_k = render_config(cfg, theta, k, float(fm_seen.times[k]), cam,
                          sub_rays=int(r["sub_rays"] if sub_rays is None else sub_rays))
    for key in ("kernel_radius", "photon_spacing", "seed", "pixel_filter"):  # render_config keeps the rest
        cfg_k["render"][key] = r[key]
    return cfg_k, camera_from_config(cfg_k["camera"])


def predict_offsets(cfg: dict, theta: Mapping[str, float], k: int, geom: Mapping[str, Any],
                    fm_seen=None) -> np.ndarray:
    """The predicted offset (px, along the normal, seen pixels) of the extracted beam centre from
    the central ray, at each point of ``geom`` (:func:`centerline_geometry`) of photo k: the
    extractor's centre in the model's photo at the MAP (:func:`pipeline.infer.photo_offset.extracted_centres`).

    Parameters
    ----------
    cfg : dict
        The experiment config as the fit used it (after :func:`pipeline.infer.fit.camera_setup`).
    theta : mapping
        The fit's MAP values (fixed parameters included).
    k : int
        The photo.
    geom : mapping
        The photo's centerline points, normals, widths, amplitudes, flags (and CSV path).
    fm_seen : ForwardModel, optional
        The forward model in seen coordinates (built from ``cfg`` if not given).

    Returns
    -------
    ndarray, shape (N,)
        NaN where neither a profile fit nor an interpolation gives one.
    """
    from ..measure.centerline.guide import _pieces
    from ..measure.centerline.offsets import signed_offsets
    from .forward import ForwardModel
    from .photo_offset import extracted_centres

    if fm_seen is None:
        fm_seen = ForwardModel(cfg, coordinates="seen")
    cfg_k, cam_k = model_render_config(cfg, theta, k, fm_seen)
    xy, nrm, s = geom["seen"], geom["normal"], geom["s"]
    n = len(xy)
    if not n:
        return np.zeros(0)
    cen = extracted_centres(cfg, cfg_k, cam_k, geom, geom.get("path"), seed=k)["mu"]
    curve = np.asarray(fm_seen(theta, k), float)
    q = xy + np.nan_to_num(cen)[:, None] * nrm
    off, dist = signed_offsets(q, nrm, _pieces(curve))
    off[~np.isfinite(cen) | (dist > 3.0)] = np.nan  # a point off the MAP beam has no prediction
    ok = np.isfinite(off)
    if not ok.any():
        return np.full(n, np.nan)
    out = np.interp(s, s[ok], off[ok])
    out[(s < s[ok][0]) | (s > s[ok][-1])] = np.nan
    return out


def corrected_points(geom: Mapping[str, np.ndarray], offset: np.ndarray, coordinates: str, cam) -> np.ndarray:
    """The centerline's points less the predicted image offset along the normal, in the likelihood's
    ``coordinates``: seen pixels directly; undistorted pixels by undistorting the corrected seen
    point with the extraction's camera ``cam`` (the CSV's undistorted point moved by the same map)."""
    off = np.nan_to_num(np.asarray(offset, float))
    seen = geom["seen"] - off[:, None] * geom["normal"]
    if coordinates == "seen":
        return seen
    return geom["undist"] + cam.undistort_pixels(seen) - cam.undistort_pixels(geom["seen"])


def summary(offsets: Sequence[np.ndarray]) -> list[dict[str, Any]]:
    """Mean, largest |offset| and count of predicted points per photo (px)."""
    out = []
    for o in offsets:
        o = np.asarray(o, float)
        ok = np.isfinite(o)
        out.append({"n": int(ok.sum()), "mean_px": float(np.mean(o[ok])) if ok.any() else None,
                    "max_abs_px": float(np.max(np.abs(o[ok]))) if ok.any() else None})
    return out


def record(offsets: Sequence[np.ndarray], geoms: Sequence[Mapping[str, np.ndarray]], theta: Mapping[str, float],
           seconds: float, rounds: list[dict]) -> dict[str, Any]:
    """fit.json's ``extra.image_offsets``: per photo the arc length and offset of each point (px,
    rounded to 1e-5 px), their summary, the theta they were computed at, the time and each round's D."""
    photos = []
    for o, g, sm in zip(offsets, geoms, summary(offsets)):
        photos.append({"s_px": [round(float(v), 4) for v in g["s"]],
                       "offset_px": [None if not math.isfinite(v) else round(float(v), 5) for v in o], **sm})
    return {"enabled": True, "theta": {k: float(v) for k, v in theta.items()}, "seconds": round(seconds, 2),
            "rounds": rounds, "photos": photos}


def apply_record(rec: Mapping[str, Any], datasets: Sequence, csv_paths: Sequence[str | Path], cfg: dict,
                 coordinates: str, source: str = "fit.json") -> None:
    """Correct the likelihood's ``datasets`` (in place) with the offsets a fit recorded.

    Raises
    ------
    InputError
        If the record does not match the centerlines (another photo count or other points).
    """
    from .forward import camera_poses

    photos = rec.get("photos") or []
    if len(photos) != len(datasets):
        raise InputError(f"{source}: image_offsets has {len(photos)} photo(s) but {len(datasets)} centerlines were given; "
                         "fit these centerlines again.")
    cams = camera_poses(cfg)
    geoms, offs = [], []
    for k, (d, p, ph) in enumerate(zip(datasets, csv_paths, photos)):
        g = centerline_geometry(p)
        s_rec = np.asarray(ph["s_px"], float)
        if len(s_rec) != len(g["s"]) or np.max(np.abs(s_rec - g["s"]), initial=0.0) > 1e-3:
            raise InputError(f"{source}: image_offsets of photo {k} were computed for other points than {p}; "
                             "fit these centerlines again.")
        off = np.array([np.nan if v is None else v for v in ph["offset_px"]], float)
        d.points = np.ascontiguousarray(corrected_points(g, off, coordinates, cams[k if len(cams) > 1 else 0]))
        geoms.append(g)
        offs.append(off)
    if rec.get("uncertainty"):  # the correction's own uncertainty, as the fit had it
        from . import offset_uncertainty

        offset_uncertainty.apply(rec["uncertainty"], datasets, geoms, offs, coordinates, cams, source)


def refit_kwargs(kw: Mapping[str, Any], x0: np.ndarray | None) -> dict[str, Any]:
    """Optimiser settings of a round: the first fit's own; a refit of corrected data polishes from
    the previous MAP (``x0``, one local start, no global stage): the correction moves the MAP by about
    one standard deviation, and the first fit's starts already answered where the global mode is."""
    if x0 is None:
        return dict(kw)
    return dict(kw, x0=np.asarray(x0, float), global_maxeval=0, n_starts=1)


def _round(r: int, res, seconds: float) -> dict[str, Any]:
    """One round's MAP and Laplace standard deviations (fit.json ``image_offsets.rounds``)."""
    return {"round": r, "converged": bool(res.converged), "estimates": dict(res.estimates or {}),
            "laplace_sd": dict(res.laplace_sd or {}), "offsets_seconds": round(seconds, 2)}


def fit_with_image_offsets(fit_once: Callable[..., Any], cfg: dict, fs: dict, params, like,
                           csv_paths: Sequence[str | Path], rounds: int = 1):
    """``rrte fit`` with the image-offset correction: fit, offsets at the MAP, corrected data, refit
    (``rounds`` times). ``fit_once(x0=None)`` fits the likelihood's current data (from ``x0``, the
    previous MAP in internal coordinates, when given: :func:`refit_kwargs`). Returns the last fit's result with ``extra["image_offsets"]`` (:func:`record`)."""
    from . import offset_uncertainty
    from .forward import ForwardModel, camera_poses

    spec = offset_uncertainty.settings(fs)  # its errors before the first fit, not after
    coords = fs["likelihood"]["coordinates"]
    geoms = [centerline_geometry(p) for p in csv_paths]
    cams = camera_poses(cfg)
    fm_seen = ForwardModel(cfg, coordinates="seen")
    fixed = {p.name: float(p.fixed) for p in params.parameters if p.fixed is not None}
    # the noise settings as configured: each round estimates them again on its own (corrected) data,
    # as a fresh rrte fit of corrected centerlines would (kept from round 0 they were the uncorrected
    # data's: D +0.41 % instead of +0.25 % on lab_series)
    noise0 = (copy.deepcopy(like.corr_length_px), copy.deepcopy(like.sigma_scale), copy.deepcopy(like.long_sd_px))
    res = fit_once()
    hist = [_round(0, res, 0.0)]
    seconds, offsets, theta = 0.0, [], {}
    for r in range(int(rounds)):
        if not res.converged:
            break
        theta = {**fixed, **{k: float(v) for k, v in (res.estimates or {}).items() if v is not None}}
        t0 = time.perf_counter()
        offsets = [predict_offsets(cfg, theta, k, g, fm_seen) for k, g in enumerate(geoms)]
        seconds += time.perf_counter() - t0
        for k, (d, g, o) in enumerate(zip(like.datasets, geoms, offsets)):
            d.points = np.ascontiguousarray(corrected_points(g, o, coords, cams[k if len(cams) > 1 else 0]))
        like.corr_length_px, like.sigma_scale, like.long_sd_px = (copy.deepcopy(v) for v in noise0)
        res = fit_once(np.asarray(res.theta))
        hist.append(_round(r + 1, res, seconds))
    unc = None
    if offsets and spec is not None and res.converged:
        # the correction's own uncertainty (pipeline.infer.offset_uncertainty), its realisations at
        # the theta of the applied offsets, so that they differ by the beam's realisation alone;
        # one more polish with it: the rounds' Laplace sds before and after give its share
        t0 = time.perf_counter()
        per, meta = offset_uncertainty.predict(cfg, theta, geoms, spec)
        offset_uncertainty.attach(like.datasets, geoms, offsets, per, coords, cams)
        unc = offset_uncertainty.record(per, meta, spec, offsets)
        unc["seconds"] = round(time.perf_counter() - t0, 2)
        like.corr_length_px, like.sigma_scale, like.long_sd_px = (copy.deepcopy(v) for v in noise0)
        res = fit_once(np.asarray(res.theta))
        hist.append({**_round(len(hist), res, seconds), "offset_uncertainty": True})
    if offsets:
        res.extra["image_offsets"] = record(offsets, geoms, theta, seconds, hist)
        if unc is not None:
            res.extra["image_offsets"]["uncertainty"] = unc
    return res


def map_fit(cfg: dict, fs: dict, params, like, csv_paths: Sequence[str | Path], kw: Mapping[str, Any]):
    """The MAP fit of ``rrte fit`` (and of ``rrte sample`` without ``--fit``): with
    ``fit.image_offsets`` :func:`fit_with_image_offsets`, else one :func:`~pipeline.infer.fit.fit_with_correlation`."""
    from .fit import fit_with_correlation

    if not enabled(fs):
        return fit_with_correlation(like, params, **kw)
    return fit_with_image_offsets(lambda x0=None: fit_with_correlation(like, params, **refit_kwargs(kw, x0)),
                                  cfg, fs, params, like, csv_paths, fs.get("image_offset_rounds", 1))


def enabled(fs: Mapping[str, Any]) -> bool:
    """Whether ``fit.image_offsets`` is on (default: on). Never with ``fit.profile: spline``: the
    renderer's medium is the physical profile, so it cannot render a fitted free-form one."""
    return bool(fs.get("image_offsets", True)) and fs.get("profile", "physical") != "spline"


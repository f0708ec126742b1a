"""The image-offset correction's own uncertainty as a term of the likelihood (issue 17).

:mod:`pipeline.infer.image_offset` predicts, at the MAP, where the beam image's Gaussian centre
lies off the central ray, from one render of the beam's light: one bundle of ``render.sub_rays``
sub-rays (one ``render.seed``) of a laser whose waist and divergence are the config's. Neither is
exact: the photo's beam is another bundle (a synthetic photo's is another seed; a real one is
the converged beam, whose waist and divergence the experimenter knows to some tolerance). The
prediction's error is smooth along the beam, so it moves the parameters without showing in the
residuals (docs/reliability.md): it must be in the covariance, not estimated from the residuals.

Here the offsets are predicted again for ``K`` realisations of what the config does not pin
down -- the render seed, and the waist and divergence drawn log-normally with the relative
standard deviations ``waist_rel_sd`` and ``divergence_rel_sd`` -- by
:func:`pipeline.infer.image_offset.predict_offsets` itself. The realisations' deviations from the
correction actually applied, ``d_k = o_k - o_0`` (each the difference of two bundles, as the
photo's offset differs from the prediction's), give an empirical covariance of the correction's
error ``C = (1 / K) sum_k d_k d_k^T`` of rank ``K``. Mapped onto the residuals (a point moved by
``delta`` along its normal moves its residual by ``J_i delta``, :func:`residual_jacobian`), it is
added to the AR(1) noise covariance as a low-rank term ``U U^T``, ``U = J d / sqrt(K)``
(:attr:`pipeline.infer.likelihood.CenterlineData.offset_factor`); the likelihood evaluates it by the
Woodbury identity (:func:`pipeline.infer.long_range.loglike_correction`, O(N K^2)).

fit.json records the realisations' offsets (``image_offsets.uncertainty``), so that ``rrte sample``
and ``rrte report`` rebuild the same term (:func:`apply`). On lab_series it is 27 % of D's Laplace
variance, its own sd of D (0.074 %) the size of the MAP's scatter over re-rendered photos (0.073 %;
docs/reliability.md).
"""

from __future__ import annotations

import copy
import math
from typing import Any, Mapping, Sequence

import numpy as np

from .. import config
from ..errors import InputError

#: ``fit.image_offset_uncertainty``'s defaults (configs/schema.json)
DEFAULTS: dict[str, Any] = {k: v["default"] for k, v in
                            config.schema()["properties"]["fit"]["properties"]["image_offset_uncertainty"]["properties"].items()}
#: the realisations' render seeds are ``SEED_STRIDE * seed + k``, far from a config's own seed
SEED_STRIDE = 1000


def settings(fs: Mapping[str, Any]) -> dict[str, Any] | None:
    """``fit.image_offset_uncertainty`` with its defaults; None when off (``realisations: 0`` or
    ``false``) or when the image-offset correction itself is off.

    Raises
    ------
    InputError
        With ``fit.likelihood.noise: student_t`` (the term is Gaussian).
    """
    from .image_offset import enabled

    raw = fs.get("image_offset_uncertainty", {})
    if raw is False or not enabled(fs):
        return None
    out = {**DEFAULTS, **(raw or {})}
    if int(out["realisations"]) <= 0:
        return None
    if (fs.get("likelihood") or {}).get("noise", "gaussian") != "gaussian":
        raise InputError("fit.image_offset_uncertainty needs fit.likelihood.noise: gaussian "
                         "(set fit.image_offset_uncertainty.realisations: 0 with student_t).")
    return out


def realisation_configs(cfg: dict, spec: Mapping[str, Any]) -> list[dict]:
    """``K`` copies of ``cfg``, each with its own render seed and a waist and divergence drawn
    log-normally about the config's (relative sd ``waist_rel_sd``, ``divergence_rel_sd``)."""
    rng = np.random.default_rng(int(spec["seed"]))
    out = []
    for k in range(int(spec["realisations"])):
        c = copy.deepcopy(cfg)
        c["render"]["seed"] = SEED_STRIDE * int(spec["seed"]) + k
        for key, sd in (("waist", spec["waist_rel_sd"]), ("divergence", spec["divergence_rel_sd"])):
            c["laser"][key] = float(cfg["laser"][key]) * math.exp(float(sd) * rng.standard_normal())
        out.append(c)
    return out


def predict(cfg: dict, theta: Mapping[str, float], geoms: Sequence[Mapping[str, np.ndarray]],
            spec: Mapping[str, Any]) -> tuple[list[np.ndarray], list[dict]]:
    """The offsets of every realisation (:func:`realisation_configs`): per photo an array (K, N), px,
    and each realisation's seed, waist and divergence."""
    from .forward import ForwardModel
    from .image_offset import predict_offsets

    confs = realisation_configs(cfg, spec)
    per = [np.full((len(confs), len(g["s"])), np.nan) for g in geoms]
    for j, c in enumerate(confs):
        fm = ForwardModel(c, coordinates="seen")
        for k, g in enumerate(geoms):
            per[k][j] = predict_offsets(c, theta, k, g, fm)
    meta = [{"seed": int(c["render"]["seed"]), "waist": float(c["laser"]["waist"]),
             "divergence": float(c["laser"]["divergence"])} for c in confs]
    return per, meta


def residual_jacobian(geom: Mapping[str, np.ndarray], offset: np.ndarray, coordinates: str, cam) -> np.ndarray:
    """``J_i``: how much point i's residual (signed distance, left of travel positive, in the
    likelihood's ``coordinates``) changes per px of image offset along its normal.

    The corrected point (:func:`pipeline.infer.image_offset.corrected_points`) moves by ``-delta``
    along the normal; the residual is that move projected on the left normal of the beam's
    direction of travel, here the tangent of the corrected points in beam order.
    """
    from .image_offset import corrected_points

    h = 1e-3
    o = np.nan_to_num(np.asarray(offset, float))
    p0 = corrected_points(geom, o, coordinates, cam)
    dp = (corrected_points(geom, o + h, coordinates, cam) - p0) / h
    t = np.gradient(p0, axis=0)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-300)
    left = np.column_stack((-t[:, 1], t[:, 0]))
    return np.sum(dp * left, axis=1)


def factor(deviations: np.ndarray, jac: np.ndarray) -> np.ndarray:
    """``U`` (N, K) of the low-rank residual covariance ``U U^T`` from the realisations' deviations
    (K, N) from the applied correction (NaN: no prediction, no term) and :func:`residual_jacobian`."""
    d = np.nan_to_num(np.asarray(deviations, float))
    return np.ascontiguousarray((jac[:, None] * d.T) / math.sqrt(max(len(d), 1)))


def record(per: Sequence[np.ndarray], meta: Sequence[dict], spec: Mapping[str, Any],
           applied: Sequence[np.ndarray]) -> dict[str, Any]:
    """fit.json's ``image_offsets.uncertainty``: the settings, each realisation's seed, waist and
    divergence, per photo the realisations' offsets (px, 1e-5) and the RMS of their deviations
    from the applied correction (px)."""
    photos = []
    for o, a in zip(per, applied):
        dev = o - np.asarray(a, float)[None, :]
        ok = np.isfinite(dev)
        photos.append({"offset_px": [[None if not math.isfinite(v) else round(float(v), 5) for v in row] for row in o],
                       "rms_deviation_px": float(np.sqrt(np.mean(dev[ok] ** 2))) if ok.any() else None})
    return {**{k: spec[k] for k in DEFAULTS}, "realisations_drawn": list(meta), "photos": photos}


def attach(datasets: Sequence, geoms: Sequence[Mapping[str, np.ndarray]], applied: Sequence[np.ndarray],
           per: Sequence[np.ndarray], coordinates: str, cams: Sequence) -> None:
    """Give each dataset (in place) its :attr:`~pipeline.infer.likelihood.CenterlineData.offset_factor`
    from the realisations ``per`` (K, N) about the ``applied`` offsets (N,)."""
    for k, (d, g, a, o) in enumerate(zip(datasets, geoms, applied, per)):
        a = np.asarray(a, float)
        dev = np.asarray(o, float) - a[None, :]
        dev[:, ~np.isfinite(a)] = np.nan  # a point the correction did not move has no correction error
        d.offset_factor = factor(dev, residual_jacobian(g, a, coordinates, cams[k if len(cams) > 1 else 0]))


def apply(rec: Mapping[str, Any], datasets: Sequence, geoms: Sequence[Mapping[str, np.ndarray]],
          applied: Sequence[np.ndarray], coordinates: str, cams: Sequence, source: str = "fit.json") -> None:
    """Rebuild the term from fit.json's ``image_offsets.uncertainty`` (:func:`record`).

    Raises
    ------
    InputError
        If the record does not match the centerlines.
    """
    photos = rec.get("photos") or []
    if len(photos) != len(datasets):
        raise InputError(f"{source}: image_offsets.uncertainty has {len(photos)} photo(s) for {len(datasets)} "
                         "centerlines; fit these centerlines again.")
    per = []
    for k, (ph, g) in enumerate(zip(photos, geoms)):
        o = np.array([[np.nan if v is None else v for v in row] for row in ph["offset_px"]], float)
        if o.ndim != 2 or o.shape[1] != len(g["s"]):
            raise InputError(f"{source}: image_offsets.uncertainty of photo {k} has another number of points "
                             "than its centerline; fit these centerlines again.")
        per.append(o)
    attach(datasets, geoms, applied, per, coordinates, cams)


def share(rec: Mapping[str, Any], name: str = "D", log_scale: bool = True) -> dict[str, float] | None:
    """What the term did to parameter ``name`` in the fit that recorded it (fit.json ``image_offsets``):
    the Laplace sd without (the round before) and with it (of ``ln x`` for a ``log_scale``
    parameter, as the fit reports it), its share of the variance (``1 - sd_without^2 / sd_with^2``)
    and the estimate's move in units of ``sd_with``. None without the term's round."""
    rounds = rec.get("rounds") or []
    if len(rounds) < 2 or not rounds[-1].get("offset_uncertainty"):
        return None
    a, b = rounds[-2], rounds[-1]
    try:
        sd0, sd1 = float(a["laplace_sd"][name]), float(b["laplace_sd"][name])
        x0, x1 = float(a["estimates"][name]), float(b["estimates"][name])
    except (KeyError, TypeError, ValueError):
        return None
    if not (sd0 > 0 and sd1 > 0):
        return None
    move = math.log(x1 / x0) if log_scale and x0 > 0 and x1 > 0 else x1 - x0
    return {"sd_without": sd0, "sd_with": sd1, "variance_share": 1.0 - sd0**2 / sd1**2,
            "shift_sd": move / sd1, "estimate_without": x0, "estimate_with": x1}


def report_text(rec: Mapping[str, Any], name: str = "D", log_scale: bool = True) -> str | None:
    """``rrte report``'s fit-diagnostics line for the term: what it did, or that it is off (None
    when the record has the term but not its round)."""
    unc = rec.get("uncertainty")
    if not unc:  # named, since it is not in the posterior (issue 17: every error source in one or the other)
        return ("not in the posterior: the correction assumes the config's beam (laser waist, divergence) "
                "and one render of it; fit.image_offset_uncertainty.realisations: 8 adds their spread to the "
                "covariance (docs/reliability.md)")
    sh = share(rec, name, log_scale)
    if sh is None:
        return None
    rms = ", ".join(f"{p['rms_deviation_px']:.3f}" if p.get("rms_deviation_px") is not None else "-"
                    for p in unc["photos"])
    # the polish with the term re-estimates the noise settings too, so the sd can also come out narrower
    part = f" ({100 * sh['variance_share']:.0f} % of its variance)" if sh["variance_share"] > 0 else ""
    return (f"{unc['realisations']} renders of the beam (render seed; waist sd {100 * unc['waist_rel_sd']:.0f} %, "
            f"divergence sd {100 * unc['divergence_rel_sd']:.0f} %) differ from the applied offsets by {rms} px RMS "
            f"(per photo); in the covariance they make {name}'s Laplace sd {sh['sd_with'] / sh['sd_without']:.2f} times "
            f"as wide{part} and move {name} by {sh['shift_sd']:+.2f} sd (fit.image_offset_uncertainty; the noise "
            "settings re-estimated with it)")

"""``rrte report``: a self-contained HTML beam-fit report per experiment (issue 6).

The report is what a scientist pastes into a lab notebook: one HTML file, figures embedded as
base64 PNG (matplotlib, ``corner``), no external files. It shows

* provenance: experiment name, sha256 of the config and of every input, software version, date;
* each photo with its extracted centerline, the rejected candidates of the extraction sidecar,
  posterior-predictive curves (the forward model at up to ``max_draws`` posterior samples) and
  the MAP curve;
* residuals vs arc length: the signed perpendicular distance of each point to the MAP curve,
  tracked along the curve exactly as the likelihood does (``pipeline.infer.likelihood``), with the
  per-point standard errors projected on the curve's normal as error bars;
* n(z) and w(z) with 68 % / 95 % posterior bands, and the truth where known;
* a corner plot, a parameter table (MAP, median, 68 % / 95 % intervals, units, truth);
* convergence diagnostics of the fit (status, reason, evaluations, time) and of the sampler
  (tau per parameter, chain length in tau, acceptance fraction, n_eff, cap hit) with a trace
  plot. A fit or posterior that did not converge is shown as NOT CONVERGED in red and every
  number that depends on it is marked as not trustworthy;
* the reproduction: each photo beside a render of the fitted experiment (``pipeline.render.render``)
  from the same camera at the photo's time, and the differences between the photo's centerline
  and the MAP forward-model curve and the render's true beam projection.

Truth comes from ``--truth`` (JSON, see :func:`load_truth`) or, for a rendered photo (EXR), from
the scene config in its header.
"""

from __future__ import annotations

import argparse
import base64
import copy
import datetime as _dt
import hashlib
import io
import json
import math
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from .. import __version__
from ..atomic import atomic_path, check_writable
from ..errors import InputError, RrteError, read_text_input

#: Parameters the forward model understands (``pipeline.infer.forward``), with their units.
KNOWN_UNITS = {"D": "m^2/s", "sigma0": "m", "h0": "m", "w_bottom": "1 (mass fraction)", "laser_dz": "m",
               "laser_tilt": "rad", "camera_dx": "m", "camera_dz": "m", "s_extra_px": "px", "sigma_scale": "1",
               "corr_length_px": "px"}
NUISANCE = ("laser_dz", "laser_tilt", "camera_dx", "camera_dz")
#: D is shown in these units too (typical sucrose-water values are 2-7 x 1e-10 m^2/s, REFERENCES.md 2).
D_UNIT = 1e-10
QUANTILES = (2.5, 16.0, 50.0, 84.0, 97.5)
TEMPLATE = Path(__file__).resolve().parent / "templates" / "report.html.j2"
#: Largest width of an image embedded in the report (keeps a 24 MP photo's report a few MB).
EMBED_MAX_WIDTH = 1600
_PER_PHOTO = re.compile(r"^(.*)_(\d+)$")


# ----------------------------------------------------------------------------- small helpers
def sha256_file(path: str | Path) -> str:
    """Hex sha256 of a file's bytes (InputError if it cannot be read)."""
    h = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    except FileNotFoundError:
        raise InputError(f"{path}: file not found.") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.__class__.__name__}).") from None
    return h.hexdigest()


def _read_json(path: str | Path, what: str) -> Any:
    path = Path(path)
    text = read_text_input(path, what)
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}:{exc.lineno}: {what} is not valid JSON ({exc.msg}).") from None


def _fmt(v: Any, digits: int = 4) -> str:
    if v is None:
        return "–"
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    try:
        f = float(v)
    except (TypeError, ValueError):
        return str(v)
    if not math.isfinite(f):
        return "–"
    return f"{f:.{digits}g}"


def _interval_digits(*intervals: Sequence[float] | None, minimum: int = 4) -> int:
    """Significant digits that resolve an interval to 1 % of its width (at least ``minimum``).

    So that the table shows whether a value (the truth) lies inside: ``[0.03, 0.03002]`` hides
    that its lower end is 0.0300012, above a truth of 0.03.
    """
    digits = minimum
    for iv in intervals:
        if not iv or iv[0] is None or iv[1] is None:
            continue
        lo, hi = float(iv[0]), float(iv[1])
        width, size = abs(hi - lo), max(abs(lo), abs(hi))
        if math.isfinite(width) and math.isfinite(size) and size > 0:
            digits = max(digits, math.ceil(math.log10(size / width)) + 2 if width > 0 else 12)
    return min(digits, 12)


def _evaluations_text(fitd: Mapping[str, Any]) -> str:
    """The fit's evaluation counts in words (``rrte fit``'s JSON ``evaluations`` and ``extra``)."""
    ev = fitd.get("evaluations") or {}
    extra = fitd.get("extra") or {}
    first, rounds = extra.get("first_stage"), extra.get("noise_rounds")
    text = f"{ev.get('total', '?')} evaluations of the log posterior in all"
    if first and rounds:
        text += (f": {first.get('evaluations', '?')} in a first fit without correlated noise, the rest in "
                 f"{rounds} round(s) of estimating the noise settings and refitting; the last round's global "
                 f"search took {ev.get('global', '?')} and its local polish {ev.get('local', '?')}")
    else:
        text += f": {ev.get('global', '?')} by the global search, {ev.get('local', '?')} by the local polish"
    return text


def _value_for_photo(theta: Mapping[str, float], name: str, k: int, default: float) -> float:
    """The forward model's rule: ``name_k`` wins over ``name`` for photo k."""
    key = f"{name}_{k}"
    if key in theta:
        return float(theta[key])
    return float(theta.get(name, default))


def _unit(name: str, fit_units: Mapping[str, str] | None = None) -> str:
    if fit_units and fit_units.get(name):
        return str(fit_units[name])
    m = _PER_PHOTO.match(name)
    base = m.group(1) if m and m.group(1) in KNOWN_UNITS else name
    return KNOWN_UNITS.get(base, "")


# ----------------------------------------------------------------------------- inputs
@dataclass
class PhotoCenterline:
    """One centerline CSV (either the extraction's or the fit's column set) and its sidecar."""

    path: Path
    s: np.ndarray            # arc length of the valid points, px
    points: np.ndarray       # (N, 2) valid points, px (the fit's coordinates)
    sigma: np.ndarray        # (N, 2) standard errors in x and y, px
    flagged: np.ndarray      # (M, 2) points flagged invalid by the extraction
    sidecar: dict | None
    sidecar_path: Path | None
    candidates: list[dict] = field(default_factory=list)
    width: np.ndarray | None = None  # fitted profile width of the valid points, px (rrte extract's CSV)


def _sidecar_path(csv_path: Path) -> Path | None:
    for side in (csv_path.with_suffix(".json"), csv_path.with_name(csv_path.name + ".json")):
        if side.is_file() and side != csv_path:
            return side
    return None


def read_centerline(path: str | Path, coordinates: str = "seen") -> PhotoCenterline:
    """Read a centerline CSV (``rrte extract``'s or ``pipeline.infer.fit.write_centerline_csv``'s columns).

    Rows whose ``flags`` carry an invalidating bit (the sidecar's ``invalid_mask``, else
    ``pipeline.measure.centerline.FLAG_INVALID``) are kept apart as flagged points; the rest are the
    measurements the fit uses.

    Parameters
    ----------
    path : path
        CSV file; its sidecar (``X.json`` or ``X.csv.json``) is read when present.
    coordinates : {'seen', 'undistorted'}
        The fit's ``likelihood.coordinates``: ``x_px, y_px`` or ``x_undist_px, y_undist_px``.

    Raises
    ------
    InputError
        Missing or unreadable file, missing columns, non-finite values in a valid row, arc length
        out of order, fewer than 3 valid points, a malformed sidecar.
    """
    from ..measure import centerline as clmod

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: centerline file not found.")
    cols = clmod.read_centerline_csv(path)
    names = set(cols)
    if coordinates == "seen":
        xy_names = ("x_px", "y_px")
        sig_names = [("sigma_x_px", "sigma_y_px"), ("sx_px", "sy_px")]
    else:
        xy_names = ("x_undist_px", "y_undist_px")
        sig_names = [("sigma_x_undist_px", "sigma_y_undist_px"), ("sigma_x_px", "sigma_y_px"), ("sx_px", "sy_px")]
    sig = next((p for p in sig_names if set(p) <= names), None)
    need = ["s_px", *xy_names]
    missing = [c for c in need if c not in names]
    if missing or sig is None:
        what = missing[0] if missing else " or ".join("/".join(p) for p in sig_names)
        raise InputError(f"{path}: centerline CSV lacks column {what}.")
    side_path = _sidecar_path(path)
    sidecar = _read_json(side_path, "centerline sidecar") if side_path else None
    if sidecar is not None and not isinstance(sidecar, dict):
        raise InputError(f"{side_path}: centerline sidecar must be a JSON object.")
    mask = int((sidecar or {}).get("invalid_mask", clmod.FLAG_INVALID))
    flags = np.nan_to_num(cols["flags"], nan=0).astype(np.int64) if "flags" in names else np.zeros(len(cols["s_px"]), np.int64)
    valid = (flags & mask) == 0
    s = cols["s_px"]
    xy = np.column_stack([cols[xy_names[0]], cols[xy_names[1]]])
    sg = np.column_stack([cols[sig[0]], cols[sig[1]]])
    bad = valid & ~(np.isfinite(s) & np.isfinite(xy).all(1) & np.isfinite(sg).all(1))
    if bad.any():
        # +2: the header line and 1-based numbering
        raise InputError(f"{path}:{int(np.flatnonzero(bad)[0]) + 2}: a valid row holds a missing or non-numeric value.")
    if np.any(sg[valid] <= 0):
        raise InputError(f"{path}:{int(np.flatnonzero(valid & (sg <= 0).any(1))[0]) + 2}: standard errors must be > 0.")
    if valid.sum() < 3:
        raise InputError(f"{path}: a centerline needs at least 3 valid points, got {int(valid.sum())}.")
    if np.any(np.diff(s[valid]) < 0):
        raise InputError(f"{path}: s_px decreases; points must be in beam order from the laser entry.")
    cands = []
    for c in (sidecar or {}).get("rejected_candidates") or []:
        try:
            cands.append({"reason": str(c.get("reason", "")), "length_px": float(c.get("length_px", math.nan)),
                          "start": [float(v) for v in c["start"]], "end": [float(v) for v in c["end"]]})
        except (KeyError, TypeError, ValueError, AttributeError):
            raise InputError(f"{side_path}: rejected_candidates entries need 'start' and 'end' pixel pairs.") from None
    fl = xy[~valid]
    return PhotoCenterline(path=path, s=s[valid], points=xy[valid], sigma=sg[valid],
                           flagged=fl[np.isfinite(fl).all(1)], sidecar=sidecar, sidecar_path=side_path,
                           candidates=cands, width=cols["width_px"][valid] if "width_px" in names else None)


def load_fit(path: str | Path, names: Sequence[str]) -> dict:
    """Read a fit JSON of ``rrte fit`` and check that it fits the config's free parameters."""
    fit = _read_json(path, "fit file")
    if not isinstance(fit, dict):
        raise InputError(f"{path}: a fit file must be a JSON object.")
    for key in ("free", "converged", "status", "reason"):
        if key not in fit:
            raise InputError(f"{path}: fit file lacks '{key}' (is it an rrte fit output?).")
    if list(fit["free"]) != list(names):
        raise InputError(f"{path}: fitted parameters {fit['free']} differ from the config's {list(names)}.")
    point = fit.get("estimates") if fit.get("estimates") is not None else fit.get("last_point")
    if not isinstance(point, dict) or any(n not in point or point[n] is None for n in names):
        raise InputError(f"{path}: fit file has neither 'estimates' nor a complete 'last_point'.")
    return fit


def load_truth(path: str | Path) -> dict[str, float]:
    """Known true parameter values from a JSON file.

    Accepted forms: ``{"parameters": {"D": 4.6e-10, ...}}``, a flat ``{"D": 4.6e-10, ...}``, or a
    scene config (or ``{"config": {...}}``) whose ``medium`` section holds D, sigma0, h0 and
    w_bottom. Names are those of the forward model (``pipeline.infer.forward``), per-photo ``_k`` allowed.
    """
    data = _read_json(path, "truth file")
    if not isinstance(data, dict):
        raise InputError(f"{path}: a truth file must be a JSON object.")
    if isinstance(data.get("config"), dict):
        data = data["config"]
    if isinstance(data.get("parameters"), dict):
        data = data["parameters"]
    elif isinstance(data.get("medium"), dict):
        data = data["medium"]
    out = {}
    for k, v in data.items():
        if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(float(v)):
            out[str(k)] = float(v)
    from ..infer.forward import PHYSICAL
    known = set(PHYSICAL) | set(KNOWN_UNITS)
    if not any((k in known) or (_PER_PHOTO.match(k) and _PER_PHOTO.match(k).group(1) in known) for k in out):
        raise InputError(f"{path}: truth file names none of the parameters {', '.join(sorted(known))}.")
    return out


def _elevation(d: Sequence[float]) -> float:
    d = np.asarray(d, float)
    return math.atan2(d[2], math.hypot(d[0], d[1]))


def truth_from_render_config(hdr: dict, cfg: dict) -> dict[str, float]:
    """True parameter values of a rendered photo: its scene config vs the fit's config."""
    from ..infer.forward import PHYSICAL

    out: dict[str, float] = {}
    med = hdr.get("medium") or {}
    for p in PHYSICAL:
        if isinstance(med.get(p), (int, float)):
            out[p] = float(med[p])
    try:
        out["laser_dz"] = float(hdr["laser"]["position"][2]) - float(cfg["laser"]["position"][2])
        out["laser_tilt"] = _elevation(hdr["laser"]["direction"]) - _elevation(cfg["laser"]["direction"])
    except (KeyError, TypeError, IndexError):
        pass
    hc, cc = hdr.get("camera") or {}, cfg.get("camera") or {}
    if hc.get("pose", "look_at") == "look_at" and cc.get("pose", "look_at") == "look_at" \
            and hc.get("position") and cc.get("position"):
        out["camera_dx"] = float(hc["position"][0]) - float(cc["position"][0])
        out["camera_dz"] = float(hc["position"][2]) - float(cc["position"][2])
    return out


@dataclass
class PosteriorData:
    """Posterior samples and diagnostics read from the emcee backend (and the summary JSON)."""

    chain: np.ndarray          # (steps, walkers, ndim), physical
    flat: np.ndarray           # (n, ndim) after burn-in and thinning, physical
    burn: int
    thin: int
    summary: dict | None
    converged: bool
    status_text: str
    tau: np.ndarray
    acceptance: np.ndarray
    warnings: list[str] = field(default_factory=list)


def load_posterior(path: str | Path, params: Any, summary_path: str | Path | None = None) -> PosteriorData:
    """Read the emcee HDF5 backend (read-only) and, if given, the sampler's summary JSON.

    Burn-in and thinning come from the summary; without one they follow ``rrte sample``'s rule
    (burn-in twice the largest tau, thinning half the smallest) and convergence counts as not
    established.
    """
    import emcee
    import h5py

    from ..infer.sample import integrated_time

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: posterior file not found.")
    summary = None
    if summary_path is not None:
        summary = _read_json(summary_path, "posterior summary")
        if not isinstance(summary, dict) or "converged" not in summary:
            raise InputError(f"{summary_path}: not an rrte sample summary (no 'converged' key).")
    try:
        with h5py.File(path, "r") as fh:
            groups = list(fh.keys())
    except OSError:
        raise InputError(f"{path}: not an HDF5 file.") from None
    name = "mcmc" if "mcmc" in groups else (groups[0] if len(groups) == 1 else "mcmc")
    try:
        backend = emcee.backends.HDFBackend(str(path), name=name, read_only=True)
        n_steps = backend.iteration
        raw = backend.get_chain() if n_steps else None
        acc = np.asarray(backend.accepted, float) / max(n_steps, 1)
    except (KeyError, OSError, AttributeError, ValueError):
        raise InputError(f"{path}: not an emcee HDF5 backend (group '{name}' missing or incomplete).") from None
    if not n_steps:
        raise InputError(f"{path}: the emcee backend holds no samples.")
    if raw.shape[2] != params.ndim:
        raise InputError(f"{path}: chain has {raw.shape[2]} parameters, the config has {params.ndim} free ones.")
    warnings = []
    if summary is not None:
        burn, thin = int(summary.get("burn_in", 0)), max(1, int(summary.get("thin", 1)))
        if int(summary.get("n_steps", n_steps)) != n_steps:
            warnings.append(f"the summary describes {summary.get('n_steps')} steps but {path.name} holds {n_steps}; "
                            "the summary is stale (rerun rrte sample).")
        tau = np.array([float(summary.get("tau", {}).get(n) or math.nan) for n in params.names])
    else:
        tau0 = integrated_time(raw)
        burn = int(min(2 * np.max(tau0), n_steps // 2)) if np.all(np.isfinite(tau0)) else n_steps // 2
        tau = integrated_time(raw[burn:])
        thin = max(1, int(0.5 * np.min(tau))) if np.all(np.isfinite(tau)) else 1
    burn = min(burn, n_steps - 1)
    flat = raw[burn::thin].reshape(-1, raw.shape[2])  # the samples rrte sample summarised
    converged = bool(summary is not None and summary.get("converged") and not warnings)
    if summary is None:
        text = "convergence not established: no sampler summary given"
    else:
        text = str(summary.get("reason", ""))
    return PosteriorData(chain=params.physical(raw), flat=params.physical(flat), burn=burn, thin=thin,
                         summary=summary, converged=converged, status_text=text, tau=tau, acceptance=acc,
                         warnings=warnings)


# ----------------------------------------------------------------------------- figures
def _png(fig) -> bytes:
    buf = io.BytesIO()
    # tight: titles and legends placed outside the axes (corner's diagonal titles, the overlay
    # legend below the photo) are kept whole
    fig.savefig(buf, format="png", dpi=fig.dpi, bbox_inches="tight", pad_inches=0.1)
    return buf.getvalue()


def _display_image(img: np.ndarray) -> np.ndarray:
    """8-bit sRGB of a linear image, at most EMBED_MAX_WIDTH wide (the caller keeps pixel extents)."""
    import cv2

    from ..render.photo import to_srgb8

    rgb = img if img.ndim == 3 else np.repeat(img[..., None], 3, axis=2)
    out = to_srgb8(np.asarray(rgb, np.float32))
    if out.shape[1] > EMBED_MAX_WIDTH:
        z = EMBED_MAX_WIDTH / out.shape[1]
        out = cv2.resize(out, (EMBED_MAX_WIDTH, max(1, int(round(out.shape[0] * z)))), interpolation=cv2.INTER_AREA)
    return out


def _bbox(*arrays: np.ndarray, pad: float = 12.0) -> tuple[float, float, float, float]:
    pts = np.concatenate([a.reshape(-1, 2) for a in arrays if a is not None and len(a)])
    pts = pts[np.isfinite(pts).all(1)]
    lo, hi = pts.min(0) - pad, pts.max(0) + pad
    return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])


def _overlay(ax, ph: "PhotoResult", map_label: str, map_style: dict, legend: bool) -> None:
    cl = ph.centerline
    for i, c in enumerate(cl.candidates):
        ax.plot([c["start"][0], c["end"][0]], [c["start"][1], c["end"][1]], color="orange", ls="--", lw=1.0,
                label="rejected candidates (sidecar)" if i == 0 else None)
    for i, curve in enumerate(ph.draw_curves):
        ax.plot(curve[:, 0], curve[:, 1], color="deepskyblue", lw=0.6, alpha=0.25,
                label=f"posterior predictive ({len(ph.draw_curves)} draws)" if i == 0 else None)
    if ph.truth_px is not None:
        ax.plot(ph.truth_px[:, 0], ph.truth_px[:, 1], color="magenta", ls=":", lw=1.2, label="truth")
    if len(ph.map_curve):
        ax.plot(ph.map_curve[:, 0], ph.map_curve[:, 1], label=map_label, **map_style)
    ax.plot(cl.points[:, 0], cl.points[:, 1], ".", color="lime", ms=2.0, label="extracted centerline")
    if len(cl.flagged):
        ax.plot(cl.flagged[:, 0], cl.flagged[:, 1], "x", color="red", ms=3.0, label="flagged points")
    if legend:
        # below the axes: inside, it would hide the beam's start (the laser enters at the left)
        # dark like the photo, so the white MAP curve and the faint draws show in it
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.18), ncol=3, fontsize=7, framealpha=1.0,
                  facecolor="0.25", labelcolor="white")


def photo_figure(ph: "PhotoResult", fit_ok: bool) -> bytes:
    """The photo with the centerline, rejected candidates, posterior-predictive and MAP curves."""
    from matplotlib.figure import Figure

    W, H = ph.width, ph.height
    fig = Figure(figsize=(10, 7.6), dpi=100, layout="constrained")
    a1, a2 = fig.subplots(2, 1, height_ratios=[H / W * 1.6, 1.0])
    ext = (-0.5, W - 0.5, H - 0.5, -0.5)
    map_label = "MAP curve" if fit_ok else "last point of the NOT CONVERGED fit (not trustworthy)"
    style = dict(color="white", lw=1.0) if fit_ok else dict(color="red", lw=1.0, ls="--")
    for ax, zoom in ((a1, False), (a2, True)):
        ax.imshow(ph.display, extent=ext, interpolation="nearest" if zoom else "antialiased")
        _overlay(ax, ph, map_label, style, legend=zoom)
        if zoom:
            x0, x1, y0, y1 = _bbox(ph.centerline.points, ph.map_curve)
            ax.set_xlim(x0, x1)
            ax.set_ylim(y1, y0)
            ax.set_aspect("auto")
            ex = (x1 - x0) / (y1 - y0) * ax.get_position().height / max(ax.get_position().width, 1e-9) * \
                fig.get_figheight() / fig.get_figwidth()
            ax.set_title(f"zoom on the beam (vertical exaggeration about x{max(ex, 1):.0f})", fontsize=9)
        else:
            ax.set_xlim(ext[0], ext[1])
            ax.set_ylim(ext[2], ext[3])
            ax.set_title(f"photo {ph.index}: {ph.image_path.name}, t = {ph.time_s:.6g} s", fontsize=10)
        ax.set_xlabel("x (px)")
        ax.set_ylabel("y (px)")
    return _png(fig)


def residual_figure(photos: Sequence["PhotoResult"], fit_ok: bool) -> bytes:
    """Signed perpendicular residuals to the MAP curve vs arc length, with standard errors."""
    from matplotlib.figure import Figure

    n = len(photos)
    fig = Figure(figsize=(10, 2.6 * n + 0.6), dpi=100, layout="constrained")
    axes = np.atleast_1d(fig.subplots(n, 1, squeeze=False)[:, 0])
    for ax, ph in zip(axes, photos):
        ok = np.isfinite(ph.residual)
        if ph.pp_band is not None:
            b = ph.pp_band
            ax.fill_between(ph.centerline.s, b[0], b[4], color="deepskyblue", alpha=0.2, lw=0,
                            label="posterior-predictive curves − MAP curve, 95 %")
            ax.fill_between(ph.centerline.s, b[1], b[3], color="deepskyblue", alpha=0.4, lw=0, label="68 %")
        ax.errorbar(ph.centerline.s[ok], ph.residual[ok], yerr=ph.residual_sigma[ok], fmt=".", ms=2, lw=0.5,
                    color="C0", ecolor="0.6", label="extracted point, 1 sigma error bar")
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set_ylabel("residual (px)")
        tag = "" if fit_ok else "  [fit NOT CONVERGED: not trustworthy]"
        ax.set_title(f"photo {ph.index}: rms {_fmt(ph.stats['rms_px'], 3)} px, chi^2/N "
                     f"{_fmt(ph.stats['chi2_per_point'], 3)} (N = {ph.stats['n']}){tag}", fontsize=9,
                     color="k" if fit_ok else "red")
        ax.legend(loc="upper right", fontsize=7)
    axes[-1].set_xlabel("arc length along the extracted centerline s (px)")
    return _png(fig)


def profile_figure(profiles: Sequence[dict], H: float, post_ok: bool, have_post: bool,
                   n_label: str = "refractive index n (589 nm, 20 °C)") -> bytes:
    """n(z) and w(z) per photo time: MAP, 68 % / 95 % posterior bands, truth; below, the same
    relative to the MAP profile (the bands are often too narrow to see on the full scale).
    ``n_label`` names the index axis with the index table's wavelength and temperature."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 8.5), dpi=100, layout="constrained")
    axes = fig.subplots(2, 2, sharey=True)
    scale = {"n": 1e4, "w": 1e3}
    for i, pr in enumerate(profiles):
        col = f"C{i % 10}"
        z = pr["z"] * 1e3
        for j, key in enumerate(("n", "w")):
            for row, rel in ((0, False), (1, True)):
                ax = axes[row, j]
                ref = pr[key + "_map"] if rel else 0.0
                f = scale[key] if rel else 1.0
                first = row == 0 and j == 0
                if pr.get(key + "_band") is not None:
                    b = pr[key + "_band"]
                    ax.fill_betweenx(z, (b[0] - ref) * f, (b[4] - ref) * f, color=col, alpha=0.18, lw=0,
                                     label=f"95 % band, t = {pr['time']:.6g} s" if first else None)
                    ax.fill_betweenx(z, (b[1] - ref) * f, (b[3] - ref) * f, color=col, alpha=0.4, lw=0,
                                     label="68 % band" if first else None)
                ax.plot((pr[key + "_map"] - ref) * f, z, color=col, lw=1.2,
                        label=f"MAP, t = {pr['time']:.6g} s" if first else None)
                if pr.get(key + "_truth") is not None:
                    ax.plot((pr[key + "_truth"] - ref) * f, z, color="k", ls="--", lw=1.0,
                            label="truth" if (first and i == 0) else None)
    axes[0, 0].set_xlabel(n_label)
    axes[0, 1].set_xlabel("mass fraction w")
    axes[1, 0].set_xlabel("n − n_MAP (1e-4)")
    axes[1, 1].set_xlabel("w − w_MAP (1e-3)")
    for ax in axes[:, 0]:
        ax.set_ylabel("height above the inner bottom z (mm)")
    axes[0, 0].set_ylim(0, H * 1e3)
    title = "posterior bands" if have_post else "no posterior given: MAP only"
    if have_post and not post_ok:
        title += " (posterior NOT CONVERGED: bands not trustworthy)"
    fig.suptitle(title, color="k" if (post_ok or not have_post) else "red", fontsize=10)
    axes[0, 0].legend(fontsize=7, loc="upper right")
    return _png(fig)


def _scaled(names: Sequence[str], x: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """Display units: D in 1e-10 m^2/s, lengths in mm."""
    x = np.array(x, float, copy=True)
    labels = []
    for i, n in enumerate(names):
        base = _PER_PHOTO.match(n).group(1) if _PER_PHOTO.match(n) else n
        if base == "D":
            x[..., i] /= D_UNIT
            labels.append(f"{n} (1e-10 m²/s)")
        elif KNOWN_UNITS.get(base) == "m":
            x[..., i] *= 1e3
            labels.append(f"{n} (mm)")
        else:
            u = KNOWN_UNITS.get(base, "")
            labels.append(f"{n} ({u})" if u else n)
    return x, labels


def corner_figure(names: Sequence[str], flat: np.ndarray, truths: Sequence[float | None], post_ok: bool) -> bytes:
    """Corner plot (``corner`` package) of the posterior samples."""
    import corner
    from matplotlib.figure import Figure

    k = len(names)
    x, labels = _scaled(names, flat)
    tv = None
    if any(t is not None for t in truths):
        tv, _ = _scaled(names, np.array([np.nan if t is None else t for t in truths], float))
        tv = [None if not np.isfinite(v) else float(v) for v in tv]
    fig = Figure(figsize=(2.2 * k + 1.5, 2.2 * k + 1.5), dpi=100)
    # titles carry the bare name (the unit is on the axis label): a long title over the last column
    # ran off the figure
    corner.corner(x, fig=fig, labels=labels, titles=list(names), truths=tv, truth_color="magenta",
                  quantiles=[0.16, 0.5, 0.84], show_titles=True, title_fmt=".4g", title_kwargs={"fontsize": 8},
                  label_kwargs={"fontsize": 8})
    if not post_ok:
        fig.suptitle("posterior NOT CONVERGED: not trustworthy", color="red", fontsize=11)
    return _png(fig)


def trace_figure(names: Sequence[str], chain: np.ndarray, burn: int) -> bytes:
    """Walker traces per parameter (at most 32 walkers, 2000 steps shown), burn-in marked."""
    from matplotlib.figure import Figure

    steps, walkers, k = chain.shape
    stride = max(1, steps // 2000)
    x, labels = _scaled(names, chain[::stride, :32])
    it = np.arange(0, steps, stride)
    fig = Figure(figsize=(10, 1.7 * k + 0.6), dpi=100, layout="constrained")
    axes = np.atleast_1d(fig.subplots(k, 1, sharex=True, squeeze=False)[:, 0])
    for i, ax in enumerate(axes):
        ax.plot(it, x[:, :, i], color="k", alpha=0.25, lw=0.5)
        ax.axvline(burn, color="red", lw=1.0, ls="--")
        ax.set_ylabel(labels[i], fontsize=8)
    axes[0].set_title(f"{min(walkers, 32)} of {walkers} walkers; red: end of burn-in ({burn} steps)", fontsize=9)
    axes[-1].set_xlabel("step")
    return _png(fig)


def reproduction_figure(ph: "PhotoResult", rep: dict, fit_ok: bool) -> bytes:
    """The photo beside the render of the fitted experiment, and their centerline differences."""
    from matplotlib.figure import Figure

    W, H = ph.width, ph.height
    fig = Figure(figsize=(11, 7.5), dpi=100, layout="constrained")
    gs = fig.add_gridspec(2, 2, height_ratios=[1.0, 0.9])
    a1, a2 = fig.add_subplot(gs[0, 0]), fig.add_subplot(gs[0, 1])
    a3 = fig.add_subplot(gs[1, :])
    ext = (-0.5, W - 0.5, H - 0.5, -0.5)
    x0, x1, y0, y1 = _bbox(ph.centerline.points, ph.map_curve, rep["truth_px"], pad=25.0)
    where = "the MAP" if fit_ok else "the fit's last point"
    for ax, img, title in ((a1, ph.display, f"photo {ph.index}"),
                           (a2, rep["display"], f"render at {where} ({rep['width']}x{rep['height']} px, "
                                                f"{rep['sub_rays']} sub-rays, {rep['seconds']:.1f} s)")):
        ax.imshow(img, extent=ext)
        ax.set_xlim(x0, x1)
        ax.set_ylim(y1, y0)
        ax.set_aspect("auto")
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("x (px of the photo)")
    a1.plot(ph.centerline.points[:, 0], ph.centerline.points[:, 1], ".", color="lime", ms=1.0)
    if len(rep["truth_px"]):
        a2.plot(rep["truth_px"][:, 0], rep["truth_px"][:, 1], ":", color="magenta", lw=0.8)
    s = ph.centerline.s
    ok = np.isfinite(ph.residual)
    # open circles under dots: the two differences often coincide to a small fraction of a pixel
    a3.plot(s[ok], ph.residual[ok], "o", ms=5, mfc="none", mew=0.8, color="C0",
            label="photo centerline − MAP forward-model curve")
    ok2 = np.isfinite(rep["d_render"])
    a3.plot(s[ok2], rep["d_render"][ok2], ".", ms=3, color="C3", label="photo centerline − render's true beam projection")
    a3.axhline(0.0, color="k", lw=0.8)
    a3.set_xlabel("arc length along the extracted centerline s (px)")
    a3.set_ylabel("signed perpendicular difference (px)")
    a3.legend(fontsize=8, loc="upper right")
    if not fit_ok:
        fig.suptitle("fit NOT CONVERGED: render at its last point, not trustworthy", color="red")
    return _png(fig)


# ----------------------------------------------------------------------------- analysis
@dataclass
class PhotoResult:
    """Everything the report shows about one photo."""

    index: int
    image_path: Path
    width: int
    height: int
    time_s: float
    display: np.ndarray
    centerline: PhotoCenterline
    map_curve: np.ndarray
    draw_curves: list[np.ndarray]
    truth_px: np.ndarray | None
    residual: np.ndarray
    residual_sigma: np.ndarray
    stats: dict
    header_config: dict | None = None
    pp_band: np.ndarray | None = None  # (5, N) posterior-predictive displacement quantiles vs the MAP curve
    #: the extraction's guide (``rrte extract --guide``) from the sidecar's info: ``source`` and the
    #: ``points`` / ``segments`` it rejected; None for an image-only extraction
    guide: dict | None = None


def _guide_of(sidecar: dict | None) -> dict | None:
    """What the sidecar says the extraction's guide did (see :class:`PhotoResult`)."""
    info = (sidecar or {}).get("info") or {}
    if not info.get("guide"):
        return None
    pts, seg = info.get("guide_rejected_points"), info.get("guide_rejected_segments")
    return {"source": str(info["guide"]), "points": pts, "segments": seg,
            "text": "did not count what it rejected (sidecar of an older rrte)" if pts is None else f"rejected {_rejected(pts, seg or 0)}"}


def _rejected(points: int, segments: int) -> str:
    return f"{points} ridge point{'' if points == 1 else 's'} ({segments} segment{'' if segments == 1 else 's'})"


def guide_text(guides: Sequence[dict | None]) -> str | None:
    """One sentence on the guided extraction, from each photo's :func:`_guide_of` (None: not
    guided): which guide, how many photos and how many points it rejected; None when no photo was
    guided."""
    g = [x for x in guides if x is not None]
    if not g:
        return None
    known = [x for x in g if x["points"] is not None]
    n = f"; the guide rejected {_rejected(sum(x['points'] for x in known), sum(x['segments'] or 0 for x in known))}" \
        if known else ""
    which = "all" if len(g) == len(guides) else f"{len(g)} of {len(guides)}"
    return f"centerlines guided by the {', '.join(sorted({x['source'] for x in g}))} ({which} photos){n}"


def _camera_section_for_render(cfg: dict, k_theta: Mapping[str, float], k: int, cam, scale: float) -> dict:
    """The camera as explicit intrinsics + rvec/tvec, shifted by the fitted camera offsets and scaled."""
    C = cam.center.copy()
    C[0] += _value_for_photo(k_theta, "camera_dx", k, 0.0)
    C[2] += _value_for_photo(k_theta, "camera_dz", k, 0.0)
    R = cam.R
    W2, H2 = max(8, int(round(cam.width * scale))), max(8, int(round(cam.height * scale)))
    sx, sy = W2 / cam.width, H2 / cam.height
    K = cam.K
    # pixel centres at integers: a pixel edge at -0.5 maps to -0.5, so c' = (c + 0.5) s - 0.5
    return dict(width=W2, height=H2, fx=float(K[0, 0] * sx), fy=float(K[1, 1] * sy),
                cx=float((K[0, 2] + 0.5) * sx - 0.5), cy=float((K[1, 2] + 0.5) * sy - 0.5),
                dist=[float(v) for v in cam.dist], calibration_file=None, pose="rvec_tvec",
                rvec=[float(v) for v in cam.rvec], tvec=[float(v) for v in (-R @ C)],
                up=list(cfg["camera"].get("up", [0.0, 0.0, 1.0])))


def render_config(cfg: dict, theta: Mapping[str, float], k: int, time_s: float, cam, *,
                  scale: float = 1.0, sub_rays: int = 16) -> dict:
    """A copy of ``cfg`` describing the fitted experiment of photo ``k`` for ``pipeline.render.render``.

    The medium takes the fitted physical parameters (D, sigma0, h0, w_bottom) at the photo's
    time, the laser its fitted height offset and tilt, the camera its fitted centre offsets, as
    the forward model applies them (``pipeline.infer.forward``); the image is ``scale`` times the
    photo's size with ``sub_rays`` laser sub-rays.
    """
    from ..infer.forward import PHYSICAL

    c = copy.deepcopy(cfg)
    for p in PHYSICAL:
        c["medium"][p] = _value_for_photo(theta, p, k, cfg["medium"][p])
    c["medium"]["time"] = float(time_s)
    las = c["laser"]
    las["position"] = [float(v) for v in las["position"]]
    las["position"][2] += _value_for_photo(theta, "laser_dz", k, 0.0)
    tilt = _value_for_photo(theta, "laser_tilt", k, 0.0)
    if tilt:
        d = np.asarray(las["direction"], float)
        d /= np.linalg.norm(d)
        h = math.hypot(d[0], d[1])
        el = math.atan2(d[2], h) + tilt
        las["direction"] = [d[0] / h * math.cos(el), d[1] / h * math.cos(el), math.sin(el)]
    c["camera"] = _camera_section_for_render(cfg, theta, k, cam, scale)
    c["render"]["sub_rays"] = int(sub_rays)
    c["render"]["supersample"] = 1
    c["render"]["mode"] = "single"
    return c


def _medium_for(cfg: dict, theta: Mapping[str, float], k: int, time_s: float) -> dict:
    from ..infer.forward import PHYSICAL

    med = dict(cfg["medium"])
    for p in PHYSICAL:
        med[p] = _value_for_photo(theta, p, k, med[p])
    med["time"] = float(time_s)
    return med


def _profile(z: np.ndarray, med: dict, H: float) -> tuple[np.ndarray, np.ndarray]:
    from ..physics import diffusion, index_table

    w = diffusion.concentration(z, med, H)
    return index_table.from_medium(med).refractive_index(w), w


def _residuals(points, s, sigma, poly, window) -> tuple[np.ndarray, np.ndarray]:
    """Signed perpendicular distances to ``poly``, tracked as ``Likelihood.residuals`` does."""
    from ..infer.likelihood import track_residuals

    poly = np.ascontiguousarray(poly, float)
    poly = poly[np.isfinite(poly).all(1)]
    if len(poly) < 2:
        nan = np.full(len(s), np.nan)
        return nan, nan
    back, factor, fwd, first = window
    S_tot = float(np.sum(np.hypot(*np.diff(poly, axis=0).T)))
    r, sig, _ = track_residuals(np.ascontiguousarray(points, float), np.ascontiguousarray(s, float),
                                np.ascontiguousarray(sigma, float), poly, back, factor, fwd, first * S_tot)
    return r, sig


@dataclass
class ReportData:
    """The computed content of a report; :func:`render_html` turns it into HTML."""

    experiment: str
    description: str
    config_path: Path
    config_sha256: str
    created: str
    inputs: list[dict]
    fit: dict
    fit_ok: bool
    posterior: PosteriorData | None
    post_ok: bool
    names: list[str]
    table: list[dict]
    photos: list[PhotoResult]
    profiles: list[dict]
    reproductions: list[dict]
    figures: dict[str, bytes]
    warnings: list[str]
    sampler_rows: list[dict]
    fit_rows: list[tuple[str, str]]
    sampler_info: list[tuple[str, str]]
    elapsed_s: float = 0.0
    #: the correlation the noise model leaves in the MAP residuals (pipeline.infer.residuals) and
    #: D's 95 % interval widened by it; None where it cannot be computed
    residual_correlation: dict | None = None
    #: the n(w) table of the config (pipeline.physics.index_table.IndexTable.record), and its
    #: one-line description for the header
    index_table: dict | None = None
    index_table_line: str = ""


def analyse(config: str | Path, images: Sequence[str | Path], centerlines: Sequence[str | Path],
            fit: str | Path, *, posterior: str | Path | None = None, summary: str | Path | None = None,
            truth: str | Path | None = None, max_draws: int = 50, band_draws: int = 400,
            reproduce: bool = True, render_max_pixels: int = 500_000, render_sub_rays: int = 16,
            seed: int = 0, progress: bool = False) -> ReportData:
    """Read and check every input, evaluate the forward model and render the figures.

    Parameters
    ----------
    config : path
        The experiment's YAML config with its ``fit`` section (the one the fit used).
    images, centerlines : sequences of paths
        One photo (or render) and its centerline CSV per entry, in the order of ``fit.times``.
    fit : path
        ``rrte fit`` JSON.
    posterior, summary : path, optional
        ``rrte sample`` emcee HDF5 backend and its summary JSON.
    truth : path, optional
        True parameter values (:func:`load_truth`); else taken from a rendered photo's EXR header.
    max_draws : int
        Posterior-predictive curves drawn per photo.
    band_draws : int
        Posterior draws behind the n(z) and w(z) bands (a 95 % band from a few hundred draws is
        good to a few % of its width; the profile is cheap).
    reproduce : bool
        Render the fitted experiment per photo (the reproduction section).
    render_max_pixels : int
        The reproduction render is scaled down to at most this many pixels (~1 s per 0.25 MP
        with 16 sub-rays on one core).
    render_sub_rays : int
        Laser sub-rays of the reproduction render.
    seed : int
        Seeds the choice of posterior draws.
    progress : bool
        Progress bar on stderr.

    Returns
    -------
    ReportData

    Raises
    ------
    InputError
        A missing or malformed input, naming the file.
    """
    from tqdm import tqdm

    from .. import imageio
    from ..infer.camera_share import camera_share
    from ..infer.fit import camera_setup, load_inference_config
    from ..infer.forward import PHYSICAL, build_forward_model, derived_quantities
    from ..infer.identified import NAME as IDENT_NAME
    from ..infer.identified import UNIT as IDENT_UNIT
    from ..infer.identified import identified_summary, mixing_length_sq, sampler_parameters
    from ..infer.sample import sample_values
    from ..infer.priors import ParameterSet
    from ..optics.camera import camera_from_config

    t_start = time.perf_counter()
    config = Path(config)
    images = [Path(p) for p in images]
    centerlines = [Path(p) for p in centerlines]
    if not centerlines:
        raise InputError("report: give at least one centerline CSV (--centerlines).")
    if len(images) != len(centerlines):
        raise InputError(f"report: {len(images)} images but {len(centerlines)} centerlines; give one image per centerline.")
    if max_draws < 0 or band_draws < 0:
        raise InputError("report: --max-draws must be >= 0.")
    # --- read and check every input before any long computation
    config_sha = sha256_file(config)
    cfg, fs = load_inference_config(config)
    camera_setup(cfg, fs, centerlines)  # the camera poses and nuisance parameters the fit had
    params = ParameterSet.from_config(fs["parameters"])
    names = params.names
    fitd = load_fit(fit, names)
    coords = fs["likelihood"]["coordinates"]
    cls = [read_centerline(p, coords) for p in centerlines]
    fm = build_forward_model(cfg)
    offsets_rec = (fitd.get("extra") or {}).get("image_offsets")
    if offsets_rec:  # the residuals of the data the fit fitted: less the beam image's offset (issue 17)
        from ..infer.image_offset import apply_record

        apply_record(offsets_rec, cls, centerlines, cfg, coords, source=str(fit))
    if len(fm.times) < len(cls):
        raise InputError(f"{config}: fit.times lists {len(fm.times)} time(s) for {len(cls)} photos.")
    # the chain is in the coordinates rrte sample moved in (pipeline.infer.identified)
    post = load_posterior(posterior, sampler_parameters(params, fm.times), summary) if posterior is not None else None
    if summary is not None and posterior is None:
        raise InputError(f"{summary}: a posterior summary needs its HDF5 backend (--posterior).")
    truth_json = load_truth(truth) if truth is not None else None
    base_dir = config.parent
    cam_cfg = camera_from_config(cfg["camera"], base_dir=base_dir)
    imgs, headers = [], []
    for p in images:
        img, meta = imageio.read_image(p)
        if (img.shape[1], img.shape[0]) != (cam_cfg.width, cam_cfg.height):
            raise InputError(f"{p}: image is {img.shape[1]}x{img.shape[0]} px but the config's camera is "
                             f"{cam_cfg.width}x{cam_cfg.height}.")
        hdr = meta.get("exr_header") or {}
        hcfg = imageio.header_json(hdr, "config", p) if "config" in hdr else None
        htruth = imageio.header_json(hdr, "truth", p) if "truth" in hdr else None
        imgs.append(img)
        headers.append((hcfg, htruth))
    inputs = [{"role": "config", "path": str(config), "sha256": config_sha}]
    image_sha = [sha256_file(p) for p in images]
    for i, (pi, pc) in enumerate(zip(images, centerlines)):
        inputs.append({"role": f"image {i}", "path": str(pi), "sha256": image_sha[i]})
        inputs.append({"role": f"centerline {i}", "path": str(pc), "sha256": sha256_file(pc)})
        if cls[i].sidecar_path is not None:
            inputs.append({"role": f"sidecar {i}", "path": str(cls[i].sidecar_path),
                           "sha256": sha256_file(cls[i].sidecar_path)})
    for role, p in (("fit", fit), ("posterior", posterior), ("summary", summary), ("truth", truth)):
        if p is not None:
            inputs.append({"role": role, "path": str(p), "sha256": sha256_file(p)})

    warnings: list[str] = list(post.warnings) if post else []
    for i, c in enumerate(cls):
        sc = c.sidecar or {}
        want = sc.get("input_sha256")
        if want and want != image_sha[i]:
            warnings.append(f"{c.sidecar_path}: was extracted from a file with another sha256 than {images[i]}.")
    from ..physics import index_table

    n_table = index_table.from_medium(cfg["medium"])
    post_table = (post.summary or {}).get("index_table") if post else None
    for role, rec in (("fit", fitd.get("index_table")), ("posterior summary", post_table)):
        if isinstance(rec, dict) and rec.get("sha256") not in (None, n_table.sha256):
            warnings.append(f"the {role} was computed with another index table (sha256 {str(rec['sha256'])[:12]}, "
                            f"{rec.get('source')}) than the config's ({n_table.sha256[:12]}, {n_table.source}).")
    fit_ok = bool(fitd.get("converged")) and fitd.get("estimates") is not None
    post_ok = bool(post is not None and post.converged)

    # --- parameter points
    fixed = {p.name: float(p.fixed) for p in params.parameters if p.fixed is not None}
    point = fitd["estimates"] if fitd.get("estimates") is not None else fitd["last_point"]
    theta_map = {**fixed, **{k: float(v) for k, v in point.items() if v is not None}}
    rng = np.random.default_rng(seed)
    draws: list[dict] = []
    band: list[dict] = []
    if post is not None and len(post.flat):
        pick = rng.choice(len(post.flat), size=min(max_draws, len(post.flat)), replace=False)
        draws = [{**fixed, **dict(zip(names, map(float, post.flat[i])))} for i in pick]
        pick_b = rng.choice(len(post.flat), size=min(band_draws, len(post.flat)), replace=False)
        band = [{**fixed, **dict(zip(names, map(float, post.flat[i])))} for i in pick_b]

    # --- truth per photo
    truth_k: list[dict | None] = []
    for k in range(len(cls)):
        hcfg = headers[k][0]
        if truth_json is not None:
            truth_k.append(dict(truth_json))
        elif hcfg is not None:
            truth_k.append(truth_from_render_config(hcfg, cfg))
        else:
            truth_k.append(None)
        if hcfg is not None:
            t_hdr = (hcfg.get("medium") or {}).get("time")
            if t_hdr is not None and abs(float(t_hdr) - fm.times[k]) > 1e-6 * max(1.0, abs(fm.times[k])):
                warnings.append(f"{images[k]}: rendered at t = {t_hdr:g} s but fit.times[{k}] = {fm.times[k]:g} s.")

    n_steps_total = 2 + 2 * len(cls) + (len(cls) if reproduce else 0)
    bar = tqdm(total=n_steps_total, desc="report", disable=not progress, leave=False)
    window = (fs["likelihood"]["window_back_px"], fs["likelihood"]["window_factor"],
              fs["likelihood"]["window_fwd_px"], fs["likelihood"]["first_window"])
    figures: dict[str, bytes] = {}
    photos: list[PhotoResult] = []
    for k, c in enumerate(cls):
        map_curve = np.asarray(fm(theta_map, k), float)
        curves = [np.asarray(fm(th, k), float) for th in draws]
        curves = [cv for cv in curves if len(cv) >= 2]
        r, rs = _residuals(c.points, c.s, c.sigma, map_curve, window)
        pp_band = None
        if len(curves) >= 5:
            # each draw's curve displacement from the MAP curve along the normal at the data points:
            # r_MAP - r_draw = (point - MAP) - (point - draw)
            off = np.array([r - _residuals(c.points, c.s, c.sigma, cv, window)[0] for cv in curves])
            with np.errstate(all="ignore"):
                pp_band = np.nanpercentile(off, QUANTILES, axis=0) if np.isfinite(off).any() else None
        ok = np.isfinite(r)
        stats = {"n": int(ok.sum()), "rms_px": float(np.sqrt(np.mean(r[ok] ** 2))) if ok.any() else None,
                 "chi2_per_point": float(np.mean((r[ok] / rs[ok]) ** 2)) if ok.any() else None,
                 "median_abs_px": float(np.median(np.abs(r[ok]))) if ok.any() else None,
                 "n_unmatched": int((~ok).sum())}
        truth_px = None
        htruth = headers[k][1]
        if htruth is not None and htruth.get("beam_px"):
            tp = np.asarray(htruth["beam_px"], float).reshape(-1, 2)
            vis = np.asarray(htruth.get("visible", [True] * len(tp)), bool)
            truth_px = tp[vis & np.isfinite(tp).all(1)]
        elif truth_k[k] is not None:
            truth_px = np.asarray(fm({**theta_map, **truth_k[k]}, k), float)
        photos.append(PhotoResult(index=k, image_path=images[k], width=imgs[k].shape[1], height=imgs[k].shape[0],
                                  time_s=float(fm.times[k]), display=_display_image(imgs[k]), centerline=c,
                                  map_curve=map_curve, draw_curves=curves, truth_px=truth_px, residual=r,
                                  residual_sigma=rs, stats=stats, header_config=headers[k][0], pp_band=pp_band,
                                  guide=_guide_of(c.sidecar)))
        bar.update(1)
        figures[f"photo_{k}"] = photo_figure(photos[-1], fit_ok)
        bar.update(1)
    figures["residuals"] = residual_figure(photos, fit_ok)

    # --- profiles
    H = float(cfg["tank"]["liquid_height"])
    z = np.linspace(0.0, H, 201)
    profiles = []
    for k in range(len(cls)):
        t = fm.times[k]
        n_map, w_map = _profile(z, _medium_for(cfg, theta_map, k, t), H)
        pr = {"time": t, "z": z, "n_map": n_map, "w_map": w_map}
        if band:
            nw = [_profile(z, _medium_for(cfg, th, k, t), H) for th in band]
            pr["n_band"] = np.percentile([a for a, _ in nw], QUANTILES, axis=0)
            pr["w_band"] = np.percentile([b for _, b in nw], QUANTILES, axis=0)
        hcfg = headers[k][0]
        if truth_json is None and hcfg is not None and isinstance(hcfg.get("medium"), dict) \
                and hcfg["medium"].get("model") in ("series", "erf", "fick"):
            Ht = float(hcfg["tank"]["liquid_height"])
            zt = np.clip(z, 0, Ht)
            pr["n_truth"], pr["w_truth"] = _profile(zt, dict(hcfg["medium"]), Ht)
        elif truth_k[k] is not None and any(p in truth_k[k] or f"{p}_{k}" in truth_k[k] for p in PHYSICAL):
            pr["n_truth"], pr["w_truth"] = _profile(z, _medium_for(cfg, {**theta_map, **truth_k[k]}, k, t), H)
        profiles.append(pr)
    figures["profiles"] = profile_figure(profiles, H, post_ok, post is not None,
                                         n_label=f"refractive index n ({n_table.wavelength_nm:g} nm, "
                                                 f"{n_table.temperature_C:g} °C)")
    bar.update(1)

    # --- parameter table
    def truth_of(name: str) -> float | None:
        m = _PER_PHOTO.match(name)
        if m and m.group(1) in set(PHYSICAL) | set(NUISANCE) and int(m.group(2)) < len(cls):
            tk = truth_k[int(m.group(2))]
            return None if tk is None else tk.get(name, tk.get(m.group(1)))
        vals = [tk.get(name) for tk in truth_k if tk is not None]
        vals = [v for v in vals if v is not None]
        if vals and np.allclose(vals, vals[0], rtol=1e-9, atol=1e-15):
            return float(vals[0])
        return None

    psum = (post.summary or {}).get("parameters", {}) if post is not None else {}
    table = []
    fit_units = fitd.get("units") or {}
    for i, n in enumerate(names):
        sd = (fitd.get("laplace_sd") or {}).get(n)
        if sd is not None and params[n].scale == "log" and theta_map.get(n) is not None:
            sd = float(theta_map[n]) * float(sd)  # the fit's sd is of ln x; delta method to x
        row = {"name": n, "unit": _unit(n, fit_units), "map": theta_map.get(n), "truth": truth_of(n),
               "laplace_sd": sd, "fixed": False}
        if post is not None:
            x = post.flat[:, i]
            s = psum.get(n) or {}
            q = np.percentile(x, QUANTILES) if len(x) else [math.nan] * 5
            row["median"] = s.get("median", q[2])
            row["ci68"] = s.get("ci68", [q[1], q[3]])
            row["ci95"] = s.get("ci95", [q[0], q[4]])
        if row["truth"] is not None and row.get("ci95"):
            row["truth_in_95"] = bool(row["ci95"][0] <= row["truth"] <= row["ci95"][1])
        base = _PER_PHOTO.match(n).group(1) if _PER_PHOTO.match(n) else n
        if base == "D":  # once, in the corner plot's unit
            sc = {k: (None if v is None else (v / D_UNIT if not isinstance(v, list) else [a / D_UNIT for a in v]))
                  for k, v in row.items() if k in ("map", "truth", "laplace_sd", "median", "ci68", "ci95")}
            row = {**row, **sc, "unit": "1e-10 m^2/s"}
        table.append(row)
    for p in params.parameters:
        if p.fixed is not None:
            table.append({"name": p.name, "unit": _unit(p.name, fit_units), "map": p.fixed, "fixed": True,
                          "truth": truth_of(p.name)})
    if post is not None:
        der = (post.summary or {}).get("derived") or {}
        if not der:
            # derived_quantities takes one sample (scalars); a few thousand samples fix the quantiles
            sub = post.flat[:: max(1, len(post.flat) // 4000)]
            rows = [derived_quantities({**fixed, **dict(zip(names, map(float, x)))}, cfg) for x in sub]
            for key in (rows[0] if rows else {}):
                q = np.percentile([r[key] for r in rows], QUANTILES)
                der[key] = {"median": q[2], "ci68": [q[1], q[3]], "ci95": [q[0], q[4]]}
        dmap = derived_quantities(theta_map, cfg)
        for key, d in der.items():
            table.append({"name": key, "unit": "m" if key.startswith("diffusion_length") else "", "derived": True,
                          "map": dmap.get(key), "median": d.get("median"), "ci68": d.get("ci68"),
                          "ci95": d.get("ci95"), "truth": None})

    # --- what the earliest photo identifies: D t + sigma0^2/2 (all one photo can say of D and sigma0)
    if "D" in theta_map and "sigma0" in theta_map:
        t_id = min(fm.times)
        tD, ts = truth_of("D"), truth_of("sigma0")
        row = {"name": f"{IDENT_NAME} (t = {t_id / 3600:g} h)", "unit": IDENT_UNIT, "derived": True,
               "map": float(mixing_length_sq(theta_map["D"], theta_map["sigma0"], t_id)),
               "truth": None if tD is None or ts is None else float(mixing_length_sq(tD, ts, t_id))}
        q68 = (fitd.get("identified") or {}).get("q68")
        if q68:  # the fit's Laplace interval of ln tau, as an sd of tau
            row["laplace_sd"] = 0.5 * (q68[1] - q68[0])
        if post is not None:
            idf = identified_summary(sample_values(post.flat, params), [t_id])
            row.update(median=idf["median"], ci68=idf["q68"], ci95=idf["q95"])
            if row["truth"] is not None:
                row["truth_in_95"] = bool(idf["q95"][0] <= row["truth"] <= idf["q95"][1])
        table.append(row)

    keys = ("map", "truth", "laplace_sd", "median", "ci68", "ci95")
    table = [{"fixed": False, "derived": False, "unit": "", **{k: None for k in keys}, **r} for r in table]
    for r in table:
        r["digits"] = _interval_digits(r.get("ci68"), r.get("ci95"))

    # --- corner and trace
    if post is not None:
        figures["corner"] = corner_figure(names, post.flat, [truth_of(n) for n in names], post_ok)
        figures["trace"] = trace_figure(names, post.chain, post.burn)
    bar.update(1)

    # --- diagnostics
    ev = fitd.get("evaluations") or {}
    st = fitd.get("status") or {}
    alg = fitd.get("algorithm") or {}
    fit_rows = [("status", "converged" if fit_ok else "NOT CONVERGED"), ("reason", str(fitd.get("reason", ""))),
                ("algorithm", f"{alg.get('global', '?')} + {alg.get('local', '?')}"),
                ("NLopt result", f"global {(st.get('global') or {}).get('name', '?')}, "
                                 f"local {(st.get('local') or {}).get('name', '?')}"),
                ("evaluations", _evaluations_text(fitd)),
                ("time", f"{_fmt(fitd.get('time_s'), 3)} s"),
                ("-log posterior", _fmt(fitd.get("objective"), 8)),
                ("starts agreeing", _fmt(fitd.get("agreement"))),
                ("at a bound", ", ".join(fitd.get("at_bound") or []) or "none"),
                ("centerlines", guide_text([p.guide for p in photos]) or "extracted from the images alone (no guide)")]
    sampler_rows, sampler_info = [], []
    if post is not None:
        sm = post.summary or {}
        steps, walkers, _ = post.chain.shape
        for i, n in enumerate(names):
            tau = post.tau[i]
            ess = (psum.get(n) or {}).get("ess")
            if ess is None and np.isfinite(tau):
                ess = (steps - post.burn) * walkers / tau
            sampler_rows.append({"name": n, "tau": tau, "length_in_tau": (steps - post.burn) / tau if tau else None,
                                 "ess": ess})
        sampler_info = [("status", "converged" if post_ok else "NOT CONVERGED"), ("reason", post.status_text),
                        ("chain", f"{steps} steps x {walkers} walkers; burn-in {post.burn}, thin {post.thin}, "
                                  f"{len(post.flat)} samples"),
                        ("target", f"{_fmt(sm.get('target_tau'))} tau (cap max_steps = {_fmt(sm.get('max_steps'))})"),
                        ("cap hit", "YES" if sm.get("cap_hit") else ("no" if sm else "unknown")),
                        ("acceptance fraction", f"mean {_fmt(np.mean(post.acceptance), 3)}, "
                                                f"min {_fmt(np.min(post.acceptance), 3)}"),
                        ("n_eff (min)", _fmt(sm.get("n_eff_min", min((r["ess"] or math.inf) for r in sampler_rows)))),
                        ("time", f"{_fmt(sm.get('time_s'), 3)} s")]
        share = camera_share(post.flat, names, "D")
        if share is not None:
            sampler_info.append(("camera share of D", f"{100 * share['variance_share']:.0f} % of the variance, "
                                                      f"{100 * share['width_share']:.0f} % of the interval width "
                                                      f"({len(share['parameters'])} camera parameters)"))

    resid = _residual_correlation(photos, fitd, theta_map, names, table, coords, window, cfg)
    if resid is not None:
        fit_rows.append(("residual correlation", resid["text"]))
        if resid["detected"]:
            warnings.append(resid["text"])
    if offsets_rec:
        fit_rows.append(("image offsets", "; ".join(
            f"photo {k}: mean {p['mean_px']:+.3f} px, largest {p['max_abs_px']:.3f} px"
            for k, p in enumerate(offsets_rec["photos"]) if p.get("n")) + " (subtracted from the points; fit.image_offsets)"))
        from ..infer.offset_uncertainty import report_text

        unc_text = report_text(offsets_rec, "D", params["D"].scale == "log") if "D" in names else None
        if unc_text:
            fit_rows.append(("image-offset uncertainty", unc_text))
    for text in widening_warnings(cls, corrected=bool(offsets_rec)):
        fit_rows.append(("widening beam", text))
        warnings.append(text)

    # --- reproduction
    reproductions = []
    if reproduce:
        from ..render import render as rmod

        scale = min(1.0, math.sqrt(render_max_pixels / float(cam_cfg.width * cam_cfg.height)))
        for k, ph in enumerate(photos):
            cam = fm.cams[k if len(fm.cams) > 1 else 0]  # the pose the fit used (markers: per photo or shared)
            rc = render_config(cfg, theta_map, k, fm.times[k], cam, scale=scale, sub_rays=render_sub_rays)
            t0 = time.perf_counter()
            try:
                res = rmod.render(rc, progress=False)
            except RrteError as exc:  # e.g. a last point whose laser misses the tank: report, don't fail
                warnings.append(f"photo {k}: the reproduction render failed ({exc}).")
                continue
            secs = time.perf_counter() - t0
            W2, H2 = rc["camera"]["width"], rc["camera"]["height"]
            tp = np.asarray(res["truth"]["beam_px"], float).reshape(-1, 2)
            vis = np.asarray(res["truth"]["visible"], bool)
            tp = tp[vis & np.isfinite(tp).all(1)]
            # render pixels -> photo pixels (inverse of c' = (c + 0.5) s - 0.5)
            tp = np.column_stack([(tp[:, 0] + 0.5) * cam.width / W2 - 0.5, (tp[:, 1] + 0.5) * cam.height / H2 - 0.5])
            d_render, _ = _residuals(cls[k].points, cls[k].s, cls[k].sigma, tp, window)
            # the forward model's MAP curve vs the renderer's own truth, both at the MAP: a check that
            # the fast exact model and the photon-mapping renderer describe the same beam
            if len(tp) >= 2:
                st_ = np.r_[0.0, np.cumsum(np.hypot(*np.diff(tp, axis=0).T))]
                d_fw, _ = _residuals(tp, st_, np.ones_like(tp), ph.map_curve, window)
            else:
                d_fw = np.array([np.nan])
            okr = np.isfinite(d_render)
            okf = np.isfinite(d_fw)
            rep = {"index": k, "display": _display_image(res["rgb"]), "width": W2, "height": H2,
                   "sub_rays": render_sub_rays, "seconds": secs, "truth_px": tp, "d_render": d_render,
                   "d_forward_vs_render": d_fw,
                   "stats": {"photo_minus_map_rms_px": ph.stats["rms_px"],
                             "photo_minus_render_rms_px": float(np.sqrt(np.mean(d_render[okr] ** 2))) if okr.any() else None,
                             "photo_minus_render_median_px": float(np.median(d_render[okr])) if okr.any() else None,
                             "forward_vs_render_median_abs_px": float(np.median(np.abs(d_fw[okf]))) if okf.any() else None,
                             "forward_vs_render_p90_abs_px": float(np.percentile(np.abs(d_fw[okf]), 90)) if okf.any() else None,
                             "matched": int(okr.sum())}}
            figures[f"reproduction_{k}"] = reproduction_figure(ph, rep, fit_ok)
            reproductions.append(rep)
            bar.update(1)
    bar.close()
    return ReportData(experiment=str(cfg.get("name") or config.stem), description=str(cfg.get("description") or ""),
                      config_path=config, config_sha256=config_sha,
                      created=_dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat(),
                      inputs=inputs, fit=fitd, fit_ok=fit_ok, posterior=post, post_ok=post_ok, names=names,
                      table=table, photos=photos, profiles=profiles, reproductions=reproductions,
                      figures=figures, warnings=warnings, sampler_rows=sampler_rows, fit_rows=fit_rows,
                      sampler_info=sampler_info, elapsed_s=time.perf_counter() - t_start,
                      residual_correlation=resid, index_table=n_table.record(), index_table_line=n_table.header_line())


def widening_warnings(centerlines: Sequence[PhotoCenterline], corrected: bool = False) -> list[str]:
    """A sentence per photo whose beam widens (:func:`pipeline.measure.centerline.offsets.widening`):
    an error of the centre that is not in the posterior (issue 17), unless the fit ``corrected`` it
    (fit.image_offsets): then the sentence says the correction relies on the beam model."""
    from ..measure.centerline.offsets import widening

    out = []
    for k, c in enumerate(centerlines):
        w = widening(c.s, c.width) if c.width is not None else None
        if w is None:
            continue
        out.append(f"photo {k}: the beam widens from {w['narrow_px']:.2f} to {w['wide_px']:.2f} px (profile sigma) "
                   f"over {w['length_px']:.0f} px of arc (between s = {w['s_range_px'][0]:.0f} and {w['s_range_px'][1]:.0f} px); "
                   "there the beam's image, and so the extracted centre, can lie ~0.1 px off the central ray the "
                   + ("forward model predicts; the fit corrected the points by the offset the renderer predicts "
                      "(fit.image_offsets), which is only as good as the config's beam model (docs/physics.md)."
                      if corrected else
                      "forward model predicts, an error the posterior does not hold (on data_synthetic/lab_series "
                      "photo 0: +0.087 px, which moves D by +0.16 %; docs/reliability.md)."))
    return out


def _residual_correlation(photos: Sequence[PhotoResult], fitd: Mapping[str, Any], theta_map: Mapping[str, float],
                          names: Sequence[str], table: Sequence[dict], coords: str,
                          window: Sequence[float], cfg: dict | None = None) -> dict | None:
    """:func:`pipeline.infer.residuals.residual_correlation` of the MAP residuals, with its sentence:
    of the points the fit fitted, i.e. less the image offsets it recorded (``cfg``: the experiment
    config, for the extraction camera of undistorted coordinates)."""
    from ..infer.fit import read_centerline_csv
    from ..infer.image_offset import apply_record
    from ..infer.residuals import NOISE_PARAMETERS, residual_correlation, widened

    settings = (fitd.get("extra") or {}).get("likelihood")
    if not settings:
        return None  # a fit JSON without its noise settings
    # whitened with the standard errors the likelihood used: the fit reads an extraction CSV's
    # sigma_perp_px as both sx and sy, the report's error bars use sigma_x/sigma_y
    fit_cls = [read_centerline_csv(ph.centerline.path, coords) for ph in photos]
    rec = (fitd.get("extra") or {}).get("image_offsets")
    if rec and cfg is not None:
        # the corrected points: the CSV's were 0.02-0.9 px off them, a slow structure that read
        # as kappa 1.67 +- 0.19 on lab_series where the fitted residuals give 0.96 +- 0.11
        apply_record(rec, fit_cls, [ph.centerline.path for ph in photos], cfg, coords)
    triples = [(*_residuals(c.points, c.s, c.sigma, ph.map_curve, window), c.s) for c, ph in zip(fit_cls, photos)]
    try:
        out = residual_correlation(triples, settings,
                                   s_extra=float(theta_map.get("s_extra_px", 0.0)),
                                   n_fitted=sum(n not in NOISE_PARAMETERS for n in names))
    except ValueError as exc:
        return {"detected": False, "text": f"not estimated ({exc})"}
    N, k = out["block_px"], out["kappa"]
    row = next((r for r in table if r["name"] == "D"), None)
    ci, centre, what = None, None, ""
    if row is not None and row.get("ci95"):
        ci, centre, what = row["ci95"], row["median"], "posterior"
    elif row is not None and row.get("laplace_sd") is not None and row.get("map") is not None:
        centre, what = row["map"], "Laplace"
        ci = [centre - 1.96 * row["laplace_sd"], centre + 1.96 * row["laplace_sd"]]
    if ci is not None:
        out["D_ci95"], out["D_ci95_widened"] = [c * D_UNIT for c in ci], [c * D_UNIT for c in widened(centre, ci, k)]
        out["D_interval"] = what
        if row.get("truth") is not None:
            lo, hi = widened(centre, ci, k)
            out["truth_in_widened_95"] = bool(lo <= row["truth"] <= hi)
    head = f"the noise model leaves correlation in the residuals at lags up to {N:g} px"
    k_txt = f"x{k:.2f} +- {out['kappa_sd']:.2f} ({out['blocks']} blocks, {out['dof']} dof)"
    if out["kappa2"] < 1.0 - 2.0 * out["null_sd"]:
        out["text"] = f"the residuals vary less than the noise model says at lags up to {N:g} px: {k_txt}"
    elif not out["detected"]:
        out["text"] = f"none detected at lags up to {N:g} px: {k_txt}, within 2 sd of 1"
    else:
        out["text"] = f"{head}: intervals may be too narrow by {k_txt}"
        if ci is not None:
            lo, hi = widened(centre, ci, k)
            out["text"] += (f"; D's 95 % interval ({what}) widened by {k:.2f}: [{lo:.4f}, {hi:.4f}] e-10 m^2/s "
                            f"(not applied to the posterior)")
    return out


# ----------------------------------------------------------------------------- HTML
def _b64(png: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


def render_html(data: ReportData) -> str:
    """The self-contained HTML of a report (jinja2 template ``templates/report.html.j2``)."""
    import jinja2

    if not TEMPLATE.is_file():
        raise InputError(f"{TEMPLATE}: report template missing from the installation.")
    env = jinja2.Environment(loader=jinja2.FileSystemLoader(str(TEMPLATE.parent)),
                             autoescape=jinja2.select_autoescape(["html", "j2"]), undefined=jinja2.StrictUndefined,
                             trim_blocks=True, lstrip_blocks=True)
    env.filters["fmt"] = _fmt
    env.filters["ci"] = lambda v, d=4: "–" if not v else f"[{_fmt(v[0], d)}, {_fmt(v[1], d)}]"
    tpl = env.get_template(TEMPLATE.name)
    figs = {k: _b64(v) for k, v in data.figures.items()}
    return tpl.render(d=data, figs=figs, version=__version__)


def build_report(config: str | Path, images: Sequence[str | Path], centerlines: Sequence[str | Path],
                 fit: str | Path, **kwargs: Any) -> str:
    """The report as an HTML string: :func:`analyse` (same arguments) then :func:`render_html`."""
    return render_html(analyse(config, images, centerlines, fit, **kwargs))


def write_report(output: str | Path, config: str | Path, images: Sequence[str | Path],
                 centerlines: Sequence[str | Path], fit: str | Path, *, figures_dir: str | Path | None = None,
                 **kwargs: Any) -> ReportData:
    """Build the report and write it atomically to ``output`` (and each figure as PNG to ``figures_dir``)."""
    check_writable(output)
    if figures_dir is not None and not Path(figures_dir).is_dir():
        raise InputError(f"{figures_dir}: figures folder does not exist.")
    data = analyse(config, images, centerlines, fit, **kwargs)
    html = render_html(data)
    if figures_dir is not None:
        for name, png in data.figures.items():
            with atomic_path(Path(figures_dir) / f"{name}.png") as tmp:
                tmp.write_bytes(png)
    with atomic_path(output) as tmp:
        tmp.write_text(html, encoding="utf-8")
    return data


# ----------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``rrte report``."""
    parser.add_argument("-c", "--config", required=True, help="experiment config (YAML) with its fit section")
    parser.add_argument("--images", nargs="+", required=True, metavar="IMG", help="photos or renders, one per centerline")
    parser.add_argument("--centerlines", nargs="+", required=True, metavar="CSV", help="centerline CSVs (sidecars beside them)")
    parser.add_argument("--fit", required=True, help="fit JSON from rrte fit")
    parser.add_argument("--posterior", help="emcee HDF5 backend from rrte sample")
    parser.add_argument("--summary", help="posterior summary JSON from rrte sample (default: POSTERIOR with .json if it exists)")
    parser.add_argument("--truth", help="JSON of true parameter values (default: from a rendered image's EXR header)")
    parser.add_argument("-o", "--output", required=True, help="HTML report to write")
    parser.add_argument("--max-draws", type=int, default=50, help="posterior-predictive curves per photo (default 50)")
    parser.add_argument("--no-reproduction", action="store_true", help="skip the renders of the fitted experiment")
    parser.add_argument("--render-max-pixels", type=int, default=500_000,
                        help="reproduction renders are scaled down to at most this many pixels (default 500000)")
    parser.add_argument("--render-sub-rays", type=int, default=16, help="laser sub-rays of the reproduction renders (default 16)")
    parser.add_argument("--figures", help="also write every figure as PNG into this existing folder")
    parser.add_argument("--seed", type=int, default=0, help="seed of the choice of posterior draws")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def command(args: argparse.Namespace) -> int:
    """``rrte report``: write the HTML; exit 0 (a non-converged fit is reported, not an error)."""
    summary = args.summary
    if summary is None and args.posterior:
        guess = Path(args.posterior).with_suffix(".json")
        summary = str(guess) if guess.is_file() else None
    if args.render_max_pixels < 64 or args.render_sub_rays < 1:
        raise InputError("report: --render-max-pixels must be >= 64 and --render-sub-rays >= 1.")
    data = write_report(args.output, args.config, args.images, args.centerlines, args.fit,
                        figures_dir=args.figures, posterior=args.posterior, summary=summary, truth=args.truth,
                        max_draws=args.max_draws, reproduce=not args.no_reproduction,
                        render_max_pixels=args.render_max_pixels, render_sub_rays=args.render_sub_rays,
                        seed=args.seed, progress=not args.quiet)
    state = [("fit " + ("converged" if data.fit_ok else "NOT CONVERGED"))]
    if data.posterior is not None:
        state.append("posterior " + ("converged" if data.post_ok else "NOT CONVERGED"))
    print(f"{args.output}: report of {data.experiment}, {len(data.photos)} photo(s); {', '.join(state)}; "
          f"{data.elapsed_s:.1f} s")
    if data.residual_correlation is not None:
        print(f"residual correlation: {data.residual_correlation['text']}")
    print(data.index_table_line)
    gt = guide_text([p.guide for p in data.photos])
    if gt is not None:
        print(gt)
    return 0

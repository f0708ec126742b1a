"""The beam's image as the extractor measures it in the photo, at a fit's MAP (issue 17).

The image-offset correction (:mod:`pipeline.infer.image_offset`) needs where the extractor would
put the centre of the beam's image if the MAP were the truth. The extractor measures a *photo*:
whole pixels integrated over the renderer's pixel filter, exposed so the core may clip
(``photo.saturation`` > 1), mosaiced, noisy, demosaiced, 8-bit, JPEG-compressed; it leaves the
clipped core and its 3 x 3 neighbours out and fits a Gaussian plus a linear background to the
flanks (:mod:`pipeline.measure.centerline.refine`). The clean radiance's own Gaussian centre is
not that: on the camera SBC's draw 6 clipping and JPEG 70 each moved D by ~+0.25 % (docs/camera.md
section 4).

So this module makes the model's photo of a band of pixels around the centerline and hands it to
the extractor's own functions:

1. the renderer's beam and background radiance of every pixel within the extractor's windows,
   sampled as the renderer samples them (the config's ``render.supersample``,
   ``render.edge_supersample`` and ``render.pixel_filter``: :func:`render_band`);
2. the exposure: the model's beam scaled so that its fitted amplitudes match the photo's (the
   centerline CSV's ``intensity`` column, the extractor's fitted amplitude, at the points not
   flagged saturated), plus the config's ambient light;
3. for an 8-bit or JPEG photo, the photo's camera stage (:func:`pipeline.render.photo.sensor`:
   Bayer mosaic, shot and read noise of ``photo.full_well`` / ``photo.read_noise``, clipping at
   the full well, demosaicing, 8-bit sRGB) and, for a JPEG, :func:`pipeline.render.photo.jpeg_bytes`
   at ``photo.jpeg_quality``, decoded as :func:`pipeline.imageio.read_image` decodes it;
4. the extractor's saturation mask (:func:`~pipeline.measure.centerline.colour._saturation`), its
   saturated half-width along the normal, its usable-pixel rule (the clipped pixels dilated by 3 x
   3) and its profile fit (:func:`~pipeline.measure.centerline.profile.fit_profiles`) in its two
   passes (:func:`two_passes`), started at the CSV's points along its normals, the pixels split
   with another branch where the CSV says the extractor split them (:func:`other_branch`). The
   CSV holds the last pass's centres and widths, not the window it fitted (centred on the first
   pass's smoothed centres, as wide as the first pass's smoothed widths): on a thin asymmetric
   profile the window moves the centre (the split scene: one fit at the CSV's points and widths
   missed the photo's centre by 0.06-0.09 px per leg, docs/extraction.md);
5. the exposure matched to the photo's fitted amplitudes twice: first with the clean model's,
   then with the model photo's own (blur lowers a thin beam's fitted peak: on a 2048-sub-ray
   render of the split scene the clean amplitudes gave 0.68 of the photo's exposure, the second
   match 1.006 of it).

The background's level is the photo's own (:func:`background_match`): no config describes the
brightness of the scene behind the tank exactly, as none describes the beam's exposure. The
config's background radiance (``render.background``) gives the pattern; its level is matched to
the photo's (read as ``rrte extract`` reads it, the extractor's localisation signal) per CSV point,
in the band's pixels clear of the beam (beyond 3 fitted widths of every CSV point, unclipped); the
config's level where it renders no background there, the photo cannot be read or nothing is clear,
with a note in the result. On the real scene, whose photo's background is 0.14 x its config's,
the extraction minus the model went from 0.405 to 0.039 px RMS (docs/extraction.md).

The noise makes each realisation's centre scatter like the photo's; the centres of ``REALISATIONS``
realisations are averaged (the extractor's *expected* centre is what the correction needs). The
photo's marker masks, spot glows, rejected ridges and whatever else differs from the config's
background in pattern (a ruler, a label; an additive reflection as far as the per-point level
does not follow it) are not modelled.
"""

from __future__ import annotations

import io
import math
import warnings
from pathlib import Path
from typing import Any, Mapping

import cv2
import numpy as np

#: noise realisations whose extracted centres are averaged
REALISATIONS = 8
#: the photo's fitted amplitudes (linear, full well 1) the exposure is matched on against the model
#: photo's: below this, away from the clipping that makes them no measure of it
EXPOSURE_MAX_AMPLITUDE = 0.7
#: the band reaches this far (px) beyond the widest fit window: the 3 x 3 dilation of the clipped
#: pixels, the demosaicing's neighbours and the saturated half-width's reach
MARGIN_PX = 5.0
#: a band pixel is clear of the beam (its background measured there) beyond this many fitted widths
#: (sd) of every CSV point: the Gaussian is under 1.2 % of its peak there
CLEAR_SIGMAS = 3.0
#: the photo's background is measured per CSV point over the clear pixels within this radius (px)
BACKGROUND_RADIUS_PX = 20.0
#: fewest clear pixels that measure a point's background (a point with fewer has none)
BACKGROUND_MIN_PIXELS = 20


def photo_kind(csv_path: str | Path | None) -> str:
    """What the centerline was extracted from, by the input the CSV's sidecar names: ``"jpeg"``,
    ``"linear"`` (EXR, 16-bit, float: no clipping, no 8-bit sensor modelled) or ``"srgb8"``
    (another 8-bit image); ``"jpeg"`` when the sidecar is missing (what a camera gives)."""
    side = _sidecar(csv_path)
    name = str(side.get("input", "")).lower()
    if name.endswith((".jpg", ".jpeg")) or not name:
        return "jpeg"
    if name.endswith((".exr", ".tif", ".tiff")) or side.get("encoding") == "linear":
        return "linear"
    return "srgb8"


def _sidecar(csv_path: str | Path | None) -> dict[str, Any]:
    """The CSV's sidecar as the fit reads it (:func:`pipeline.infer.fit._sidecar`), {} without one."""
    from .fit import _sidecar as read_sidecar

    return (read_sidecar(Path(csv_path)) or {}) if csv_path is not None else {}


def extract_settings(cfg: Mapping[str, Any], csv_path: str | Path | None = None) -> dict[str, Any]:
    """The extract section the centerline was measured with (its sidecar's), else the config's."""
    from ..measure.centerline.settings import EXTRACT_DEFAULTS, extract_config

    sec = (_sidecar(csv_path).get("config") or {}).get("extract") or cfg.get("extract") or {}
    return extract_config({k: v for k, v in dict(sec).items() if k in EXTRACT_DEFAULTS})


def band_pixels(xy: np.ndarray, nrm: np.ndarray, half_w: np.ndarray, half_len: float,
                shape: tuple[int, int]) -> np.ndarray:
    """Integer pixels (M, 2: x, y) inside the image within ``half_w + MARGIN_PX`` across and
    ``half_len + MARGIN_PX`` along the curve of every point."""
    H, W = shape
    out = []
    for (cx, cy), (nx, ny), hw in zip(xy, nrm, half_w):
        r = int(math.ceil(max(hw, half_len) + MARGIN_PX))
        gx, gy = np.meshgrid(np.arange(round(cx) - r, round(cx) + r + 1), np.arange(round(cy) - r, round(cy) + r + 1))
        dx, dy = gx - cx, gy - cy
        keep = (np.abs(dx * nx + dy * ny) <= hw + MARGIN_PX) & (np.abs(-dx * ny + dy * nx) <= half_len + MARGIN_PX)
        out.append(np.column_stack((gx[keep], gy[keep])))
    if not out:
        return np.zeros((0, 2), np.int64)
    p = np.vstack(out)
    p = p[(p[:, 0] >= 0) & (p[:, 0] < W) & (p[:, 1] >= 0) & (p[:, 1] < H)]
    lin = np.unique(p[:, 1].astype(np.int64) * W + p[:, 0])  # unique on one key: 10x faster than on rows
    return np.column_stack((lin % W, lin // W))


def render_band(cfg_k: dict, cam, pix: np.ndarray) -> np.ndarray:
    """Beam and background radiance (M, 2) of the whole pixels ``pix`` (M, 2 integers) of ``cam``,
    sampled as the renderer samples a pixel (:func:`pipeline.render.render.camera_stage`): the
    mean of ``render.supersample``^2 camera rays placed by ``render.pixel_filter``
    (:func:`pipeline.render.pixels.sample_offsets`, each pixel's own strata), and with
    ``render.edge_supersample`` a pilot of pixel centres first whose edge pixels
    (:func:`pipeline.render.render.edge_pixels`) get edge_supersample^2 rays
    (:func:`pipeline.render.render.pixel_sampling`)."""
    from ..optics import scene as sc
    from ..physics import medium as md
    from ..render import pixels as px
    from ..render import render as R

    r = cfg_k["render"]
    scene = sc.tank_scene(cfg_k, liquid=md.liquid_from_config(cfg_k), extra_points=np.array([cam.center]))
    filt, k, ke, fsig = R.pixel_sampling(r)
    seed, W, H = int(r.get("seed", 0)), int(cam.width), int(cam.height)
    if not len(pix):
        return np.zeros((0, 2))

    def sampled(sel: np.ndarray, kk: int) -> np.ndarray:
        # each pixel's own jittered strata, as the renderer draws them (one pattern for all pixels
        # would shift the whole band by its jitter: 0.13 px on the camera SBC's draw 6)
        off = np.stack([px.sample_offsets(kk, filt, seed, int(y) * W + int(x), fsig) for x, y in pix[sel]])
        rays = (pix[sel][:, None, :].astype(float) + off).reshape(-1, 2)
        return R.radiance_at_pixels(cfg_k, scene, cam, rays).reshape(int(sel.sum()), kk * kk, 2).mean(axis=1)

    every = np.ones(len(pix), bool)
    if ke <= k:
        return sampled(every, k) if k > 1 else R.radiance_at_pixels(cfg_k, scene, cam, pix.astype(float))
    pilot = R.radiance_at_pixels(cfg_k, scene, cam, pix.astype(float))
    img = np.zeros((H, W))
    img[pix[:, 1], pix[:, 0]] = pilot.sum(axis=1)
    edge = R.edge_pixels(img, filt, fsig)[pix[:, 1], pix[:, 0]]
    out = pilot.copy()
    if k > 1:
        out[~edge] = sampled(~edge, k)
    if edge.any():
        out[edge] = sampled(edge, ke)
    return out


def _fit_at(img: np.ndarray, usable: np.ndarray, xy: np.ndarray, nrm: np.ndarray, half_w: np.ndarray,
            sigma: np.ndarray, ecfg: Mapping[str, Any], other=None) -> np.ndarray:
    """The extractor's profile fit (:func:`~pipeline.measure.centerline.profile.fit_profiles`) of
    ``img`` at the points, the pixels split with the other branch where ``other`` (:func:`other_branch`)
    says: (N, 6) parameters, NaN where a fit failed."""
    from ..measure.centerline.profile import fit_profiles

    n = len(xy)
    half_len = 0.5 * float(ecfg["window_length_px"])
    max_pix = int((2 * half_len + 3) * (2 * float(np.max(half_w, initial=1.0)) + 3) * 2.2) + 16
    c = np.ascontiguousarray
    has_o, o, on = other if other is not None else (np.zeros(n, np.bool_), np.zeros((n, 2)), np.zeros((n, 2)))
    params, stats, *_ = fit_profiles(c(img, dtype=np.float64), c(usable), c(xy[:, 0]), c(xy[:, 1]), c(nrm[:, 0]),
                                     c(nrm[:, 1]), c(has_o), c(o[:, 0]), c(o[:, 1]), c(on[:, 0]), c(on[:, 1]),
                                     half_len, c(half_w), c(sigma), max_pix, 60)
    params[stats[:, 0] != 0] = np.nan
    return params


def pieces_of(xy: np.ndarray, step: float) -> np.ndarray:
    """Piece index of each CSV point: a new piece after a step over 3 ``step_px`` (where the
    extractor's curve jumped; the rows of invalid fits left out make shorter gaps)."""
    if len(xy) < 2:
        return np.zeros(len(xy), np.int64)
    return np.concatenate([[0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T) > 3.0 * step)]).astype(np.int64)


def two_passes(loc: np.ndarray, usable: np.ndarray, sat_loc: np.ndarray, xy: np.ndarray, nrm: np.ndarray,
               piece: np.ndarray, ecfg: Mapping[str, Any], other=None) -> tuple[np.ndarray, np.ndarray]:
    """The extractor's two passes of profile fits (:func:`pipeline.measure.centerline.refine._refine`)
    on ``loc``, started at the points ``xy`` along the normals ``nrm``: the first with windows of
    ``profile_halfwidth_sigma`` x ``beam_sigma_px`` (plus the saturated half-width), its valid
    centres and widths the second's start and window
    (:func:`pipeline.measure.centerline.refine.second_pass_start`, as the extractor's).

    Returns
    -------
    params : ndarray, shape (N, 6)
        The second pass's fit (:func:`~pipeline.measure.centerline.profile.fit_profiles`), its
        centre (column 1) as the offset from ``xy`` along ``nrm``; NaN where a fit failed or its
        centre is implausible (more than max(1.5, 0.75 widths) from its window's centre; the
        CSV's points passed the extractor's other rules in the photo).
    sigma_est : ndarray, shape (N,)
        The second pass's window width (sd, px).
    """
    from ..measure.centerline.profile import _saturated_halfwidth, _width_trend
    from ..measure.centerline.refine import second_pass_start

    sig0, hw_sig = float(ecfg["beam_sigma_px"]), float(ecfg["profile_halfwidth_sigma"])
    step = float(ecfg["step_px"])
    reach = 6.0 * sig0 + 10
    pts, s_est = np.asarray(xy, float), np.full(len(xy), sig0)
    for it in range(2):
        sat_half = _saturated_halfwidth(sat_loc, pts, nrm, reach)
        params = _fit_at(loc, usable, pts, nrm, hw_sig * s_est + sat_half, s_est, ecfg, other)
        mu, sg = params[:, 1], params[:, 3]
        fin = np.isfinite(mu)
        trend = _width_trend(sg, fin) if fin.any() else np.full(len(sg), sig0)
        ok = fin & (np.abs(mu) <= np.maximum(1.5, 0.75 * trend))
        if it == 0 and ok.any():
            ok &= (sg >= 0.4 * trend) & (sg <= 2.5 * trend)  # the extractor's width rule: which fits re-centre
            pts, s_est = second_pass_start(pts, nrm, mu, sg, ok, piece, step, sig0, s_est)
    params = params.copy()
    params[:, 1] = np.sum((pts - xy) * nrm, axis=1) + mu
    params[~ok] = np.nan
    return params, s_est


def other_branch(geom: Mapping[str, np.ndarray], reach: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the extractor split a window's pixels with another branch of the beam (its
    ``near_other_branch`` flag in the CSV): the nearest point of the curve within ``reach`` px that
    is another branch by the extractor's rule
    (:func:`pipeline.measure.centerline.refine.nearest_other_branch`), with its normal.
    Returns ``has_other`` (N,), the other point (N, 2) and its normal (N, 2). A rejected ridge the
    extractor split with is not in the CSV: those windows are fitted whole."""
    from ..measure.centerline.refine import nearest_other_branch
    from ..measure.centerline.result import FLAG_NEAR_BRANCH

    xy, nrm, s = (np.asarray(geom[k], float) for k in ("seen", "normal", "s"))
    n = len(xy)
    has_o, o, on = np.zeros(n, np.bool_), np.zeros((n, 2)), np.zeros((n, 2))
    near = (np.nan_to_num(np.asarray(geom["flags"], float)).astype(np.int64) & FLAG_NEAR_BRANCH) != 0
    if not near.any():
        return has_o, o, on
    j, _ = nearest_other_branch(xy, s, reach, which=near)
    has_o = j >= 0
    o[has_o], on[has_o] = xy[j[has_o]], nrm[j[has_o]]
    return has_o, o, on


def _amplitude_ratio(A_photo: np.ndarray, A_model: np.ndarray, unsat: np.ndarray) -> float:
    """Median ratio of the photo's fitted amplitudes to the model's, over the points whose core did
    not clip (all valid points where fewer than 10 did); NaN where none is valid."""
    ratio = A_photo / A_model
    good = np.isfinite(ratio) & (ratio > 0)
    use = good & unsat if (good & unsat).sum() >= 10 else good
    return float(np.median(ratio[use])) if use.any() else math.nan


def photo_signal(csv_path: str | Path | None, ecfg: Mapping[str, Any], shape: tuple[int, int]
                 ) -> tuple[np.ndarray | None, np.ndarray | None, str]:
    """The photo the centerline was extracted from (its sidecar's ``input``: as written, else
    beside the CSV), read as ``rrte extract`` reads it (:func:`pipeline.imageio.read_image`), as
    the extractor's localisation signal (:func:`~pipeline.measure.centerline.colour._colour_signals`).

    Returns
    -------
    loc : ndarray (H, W) or None
        The signal; None where the photo cannot be used (then ``note`` says why).
    sat : ndarray (H, W) of bool or None
        Its clipped localisation pixels (:func:`~pipeline.measure.centerline.colour._saturation`).
    note : str
        Which file was read, or why none was.
    """
    from ..errors import InputError
    from ..imageio import read_image
    from ..measure.centerline.colour import _colour_signals, _saturation
    from ..measure.centerline.output import _sha256

    side = _sidecar(csv_path)
    name = side.get("input")
    if not name:
        return None, None, "the CSV's sidecar names no input photo"
    cands = [Path(name)] + ([Path(csv_path).parent / Path(name).name] if csv_path is not None else [])
    path = next((c for c in cands if c.is_file()), None)
    if path is None:
        return None, None, f"the photo {name} is not found (nor beside the CSV)"
    want = side.get("input_sha256")
    if want and _sha256(path) != want:
        return None, None, f"{path} is not the photo the CSV was extracted from (its SHA-256 differs)"
    H, W = shape
    try:
        img, meta = read_image(path, expect_size=(W, H))
        _, loc, chans = _colour_signals(img, dict(ecfg), str(path))
    except InputError as err:
        return None, None, f"{path}: {err}"
    sat, _ = _saturation(img, meta, dict(ecfg), chans)
    return loc, sat, str(path)


def background_match(photo: np.ndarray, m0: np.ndarray, m1: np.ndarray, pix: np.ndarray, clear: np.ndarray,
                     xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The photo's background level against the model's, per CSV point: the least-squares scale
    ``f`` of ``photo - m0 = f (m1 - m0)`` (``m0`` the model's signal without background, ``m1`` with
    it) over the ``clear`` band pixels (``pix``) within :data:`BACKGROUND_RADIUS_PX` of the point.

    Returns
    -------
    f : ndarray (N,)
        NaN where fewer than :data:`BACKGROUND_MIN_PIXELS` pixels are clear or the model has no
        background there.
    n : ndarray (N,)
        The clear pixels each point's scale was measured on.
    """
    from scipy.spatial import cKDTree

    q = pix[clear]
    f, n = np.full(len(xy), np.nan), np.zeros(len(xy), np.int64)
    if not len(q) or not len(xy):
        return f, n
    a = (photo - m0)[q[:, 1], q[:, 0]].astype(float)
    b = (m1 - m0)[q[:, 1], q[:, 0]].astype(float)
    for i, sel in enumerate(cKDTree(q).query_ball_point(xy, BACKGROUND_RADIUS_PX)):
        n[i] = len(sel)
        bb = float(np.dot(b[sel], b[sel])) if sel else 0.0
        if len(sel) >= BACKGROUND_MIN_PIXELS and bb > 0:
            f[i] = float(np.dot(a[sel], b[sel])) / bb
    return f, n


def _read_back(img8: np.ndarray, kind: str, quality: int) -> np.ndarray:
    """The 8-bit sRGB image as :func:`pipeline.imageio.read_image` gives it (linear), through a JPEG
    at ``quality`` first for a JPEG photo."""
    from PIL import Image

    from ..imageio import _decode_integer
    from ..render.photo import jpeg_bytes

    if kind == "jpeg":
        with Image.open(io.BytesIO(jpeg_bytes(img8, quality))) as im:
            img8 = np.asarray(im.convert("RGB"))
    return _decode_integer(img8, Path("<model>"))[0]


def _photo_background(photos, scale: float, csv_path, ecfg: Mapping[str, Any], shape: tuple[int, int],
                      pix: np.ndarray, xy: np.ndarray, sigma: np.ndarray, beam: np.ndarray, bg: np.ndarray, how: str):
    """The background's exposure of the model photo (``photos(k, kb, 1, None)``: one noise-free photo
    with the beam at exposure ``k`` and the config's background at ``kb``) matched to the photo's:
    ``kb`` (a number, or per pixel for ``how="local"``; None for the config's level: the beam's
    exposure, whatever it becomes) and the result's ``background`` entry."""
    from scipy.ndimage import median_filter
    from scipy.spatial import cKDTree

    from ..measure.centerline.colour import _colour_signals, _saturation

    info: dict[str, Any] = {"source": "config", "points": 0}
    if how == "config":
        info["note"] = "the config's background level (background='config')"
        return None, info
    if not np.any(bg[pix[:, 1], pix[:, 0]] > 0):
        info["note"] = "the config renders no background in the band (render.background): none to match"
        return None, info
    loc_p, sat_p, note = photo_signal(csv_path, ecfg, shape)
    info["note"] = note
    if loc_p is None or not len(pix) or not len(xy):
        info["note"] = f"the config's background level: {note}"
        warnings.warn(f"photo model: {info['note']}", stacklevel=3)
        return None, info

    def signal(kb) -> tuple[np.ndarray, np.ndarray]:
        (img,), meta = photos(scale, kb, 1, None)
        _, loc, chans = _colour_signals(img, dict(ecfg), "<model>")
        return loc, _saturation(img, meta, dict(ecfg), chans)[0]

    # clear of the beam: beyond CLEAR_SIGMAS fitted widths of every CSV point, where the model's
    # beam is under 1 % of its peak, and away from the photo's clipped pixels (their 5 x 5 block)
    d, near = cKDTree(xy).query(pix)
    b_pix = beam[pix[:, 1], pix[:, 0]]
    peak = float(np.max(b_pix, initial=0.0))
    sat_p = cv2.dilate(sat_p.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    clear = (d > CLEAR_SIGMAS * sigma[near]) & (b_pix <= 0.01 * peak) & ~sat_p[pix[:, 1], pix[:, 0]]
    m0, _ = signal(0.0)
    f = np.ones(len(xy))
    for _ in range(2):
        # twice: the config's background may clip in the model (its clipped pixels are left out),
        # at the first match's level it does not
        kb_try = scale * (float(np.nanmedian(f)) if np.isfinite(f).any() else 1.0)
        m1, sat_m = signal(kb_try)
        fi, n = background_match(loc_p, m0, m1, pix, clear & ~sat_m[pix[:, 1], pix[:, 0]], xy)
        f = fi * kb_try / scale
    ok = np.isfinite(f)
    if not ok.any():
        info["note"] = f"the config's background level: no clear band pixels in {note}"
        warnings.warn(f"photo model: {info['note']}", stacklevel=3)
        return None, info
    fg = float(np.median(f[ok]))
    info.update(source="photo", points=int(ok.sum()), point_scale_iqr=[float(v) for v in np.percentile(f[ok], [25, 75])])
    if how == "global":
        return scale * fg, info
    # per point, smoothed along the curve; a point without clear pixels takes the global scale
    fl = median_filter(np.where(ok, f, fg), size=21, mode="nearest")
    H, W = shape
    kb = np.full((H, W), scale * fg)
    kb[pix[:, 1], pix[:, 0]] = scale * fl[near]
    return kb, info


def extracted_centres(cfg: dict, cfg_k: dict, cam, geom: Mapping[str, np.ndarray], csv_path: str | Path | None = None,
                      realisations: int = REALISATIONS, seed: int = 0, noise: bool = True,
                      background: str = "local") -> dict[str, Any]:
    """Where the extractor would put the beam's centre in the model's photo at each point of ``geom``.

    Parameters
    ----------
    cfg : dict
        The experiment config (its ``photo`` section: the sensor; ``extract``: the settings where
        the CSV's sidecar has none).
    cfg_k : dict
        The render config at the MAP (:func:`pipeline.workflow.report.render_config`).
    cam : Camera
        The camera the renderer uses for ``cfg_k``.
    geom : mapping
        The CSV's points (``seen``), normals, widths, amplitudes (``intensity``) and flags
        (:func:`pipeline.infer.image_offset.centerline_geometry`).
    csv_path : path, optional
        The CSV: its sidecar says what the photo was (JPEG, 8-bit, linear) and the extract settings.
    realisations : int
        Noise realisations averaged (an 8-bit photo; a linear one has no noise modelled).
    seed : int
        Their random seed.
    noise : bool
        Without (False): one noise-free photo of the model.
    background : {"local", "global", "config"}
        The background's level: the photo's per point (:func:`background_match`; each band pixel
        the scale of its nearest point, a running median over 21 points), the photo's as one scale
        of the config's background (the points' median), or the config's. Per point follows light
        the config does not hold (the real scene's reflection band: docs/extraction.md).

    Returns
    -------
    dict
        ``mu`` (N,): the extracted centre's offset from the CSV point along its normal (px, NaN
        where no fit), ``mu_clean`` (N,): the same fit's centre in the clean, unclipped model
        (the radiance's own centre, what the correction predicted before), ``scale`` (the
        exposure), ``saturated`` (N,): the fraction of realisations in which the point's window
        had clipped pixels, ``n_pixels``, ``kind`` and ``background``: ``source`` (``"photo"`` or
        ``"config"``), ``scale`` (the model's background over the config's, relative to the beam),
        ``points`` (the points whose background was measured) and ``point_scale_iqr`` (their
        scales' quartiles), ``note`` (the photo read, or why the config's level was used).
    """
    if background not in ("local", "global", "config"):
        raise ValueError(f"background must be 'local', 'global' or 'config', not {background!r}")
    from ..measure.centerline.colour import _colour_signals, _saturation
    from ..measure.centerline.profile import _saturated_halfwidth
    from ..measure.centerline.result import FLAG_NEAR_BRANCH, FLAG_SATURATED
    from ..render.photo import sensor
    from ..render.render import laser_rgb

    ecfg = extract_settings(cfg, csv_path)
    kind = photo_kind(csv_path)
    W, H = int(cfg_k["camera"]["width"]), int(cfg_k["camera"]["height"])
    xy, nrm = np.asarray(geom["seen"], float), np.asarray(geom["normal"], float)
    sig0 = float(ecfg["beam_sigma_px"])
    hw_sig = float(ecfg["profile_halfwidth_sigma"])
    sigma = np.clip(np.nan_to_num(np.asarray(geom["width"], float), nan=sig0), 0.5 * sig0, 3 * sig0)
    sigma = np.maximum(sigma, 0.5)
    reach = 6.0 * sig0 + 10
    # the widest window a clipped core can open: the extractor adds the saturated half-width
    half_w_max = hw_sig * sigma + 3.0 * sigma + 2.0
    half_len = 0.5 * float(ecfg["window_length_px"])
    pix = band_pixels(xy, nrm, half_w_max, half_len, (H, W))
    rad = render_band(cfg_k, cam, pix)
    colour = np.asarray(laser_rgb(cfg_k["laser"]["wavelength"]), float)
    beam = np.zeros((H, W))
    bg = np.zeros((H, W))
    beam[pix[:, 1], pix[:, 0]] = rad[:, 0]
    bg_level = float(np.median(rad[:, 1])) if len(rad) else 0.0
    bg[:] = bg_level  # a smooth background outside the band: no edge for the demosaicing or the JPEG
    bg[pix[:, 1], pix[:, 0]] = rad[:, 1]
    # exposure: the clean model's fitted amplitudes against the photo's, where the photo's core did not clip
    _, clean_loc, _ = _colour_signals(beam[..., None] * colour, ecfg, "<model>")
    other = other_branch(geom, float(np.max(half_w_max, initial=1.0)) + 3.0 * sig0)
    p_clean = _fit_at(clean_loc, np.ones((H, W), np.bool_), xy, nrm, hw_sig * sigma, sigma, ecfg, other)
    A_photo = np.asarray(geom.get("intensity", np.full(len(xy), np.nan)), float)
    flags = np.asarray(geom.get("flags", np.zeros(len(xy))), float)
    unsat = (np.nan_to_num(flags).astype(np.int64) & FLAG_SATURATED) == 0
    scale = _amplitude_ratio(A_photo, p_clean[:, 0], unsat)
    out = {"scale": scale, "n_pixels": int(len(pix)), "kind": kind, "mu_clean": p_clean[:, 1]}
    if not math.isfinite(scale):
        out.update(mu=np.full(len(xy), np.nan), saturated=np.zeros(len(xy)))
        return out
    p = cfg["photo"]
    piece = pieces_of(xy, float(ecfg["step_px"]))

    def photos(k: float, kb, n_real: int, rng) -> tuple[list[np.ndarray], dict]:
        # k: the beam's exposure; kb: the background's (a number or per pixel)
        rad = beam[..., None] * colour * k + (bg * kb)[..., None]
        if kind == "linear":
            return [rad.astype(np.float32)], {"encoding": "linear", "saturation": math.inf}
        # the photo's units are the full well: scale and ambient as fractions of it
        e = (rad + float(p["ambient"])) * float(p["full_well"])
        return ([_read_back(sensor(e, p, rng), kind, int(p["jpeg_quality"])) for _ in range(n_real)],
                {"encoding": "srgb", "saturation": 1.0})

    def measured(img: np.ndarray, meta: dict) -> tuple[np.ndarray, np.ndarray]:
        _, loc, chans = _colour_signals(img, ecfg, "<model>")
        sat_loc, _ = _saturation(img, meta, ecfg, chans)
        usable = ~cv2.dilate(sat_loc.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        params = two_passes(loc, usable, sat_loc, xy, nrm, piece, ecfg, other)[0]
        sat_half = _saturated_halfwidth(sat_loc, xy, nrm, reach)
        lost = ~np.isfinite(params[:, 1])
        if lost.any():
            # a point the emulated passes lose (on a clipped core: the second pass's fit failed
            # where the photo's did not, the CSV holds it): one fit at the CSV's point and width
            one = _fit_at(loc, usable, xy, nrm, hw_sig * sigma + sat_half, sigma, ecfg, other)
            one[~(np.abs(one[:, 1]) <= np.maximum(1.5, 0.75 * sigma))] = np.nan
            params[lost] = one[lost]
        return params, sat_half

    kb, out["background"] = _photo_background(photos, scale, csv_path, ecfg, (H, W), pix, xy, sigma, beam, bg,
                                              background)
    scale_bg = scale  # the exposure the points' background scales were measured against
    # the blur lowers a thin beam's fitted peak: the exposure again, on the model photo's own
    # amplitudes (noise-free), where they scale with it (no clipped pixel near: a linear photo's
    # scale exactly, and a nearly clipped one's are no measure of it)
    linear_fit = unsat & (A_photo < EXPOSURE_MAX_AMPLITUDE)
    if kind != "linear" and linear_fit.sum() >= 10:
        (img0,), meta0 = photos(scale, scale if kb is None else kb, 1, None)
        again = _amplitude_ratio(np.where(linear_fit, A_photo, np.nan), measured(img0, meta0)[0][:, 0], linear_fit)
        if math.isfinite(again):
            scale *= again
    out["scale"] = scale
    if kb is None:  # the config's level: the background exposed as the beam is
        kb = scale
    out["background"]["scale"] = float(np.median(np.atleast_1d(kb)) / scale)
    if "point_scale_iqr" in out["background"]:
        out["background"]["point_scale_iqr"] = [v * scale_bg / scale for v in out["background"]["point_scale_iqr"]]
    sets, meta = photos(scale, kb, int(realisations) if noise else 1,
                        np.random.default_rng([17, int(seed)]) if noise and kind != "linear" else None)
    mus, sats = [], []
    for img in sets:
        params, sat_half = measured(img, meta)
        mus.append(params[:, 1])
        sats.append(sat_half > 0)
    # a window the extractor split with a line the CSV does not hold (a rejected ridge: a ghost, the
    # bottom glass's glow) cannot be fitted as it was: no prediction there (interpolated along the
    # curve by the caller; the test_chain scene's bridged bounce: 0.54 px from the whole window)
    unknown = ((np.nan_to_num(flags).astype(np.int64) & FLAG_NEAR_BRANCH) != 0) & ~other[0]
    for mu in mus:
        mu[unknown] = np.nan
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns: no centre
        mu = np.nanmean(np.vstack(mus), axis=0)
    out.update(mu=mu, saturated=np.mean(np.vstack(sats), axis=0))
    return out


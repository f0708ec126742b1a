"""Step 1, colour: the detection signal (the laser colour's excess over the other channels) and the
localisation signal (the laser's own channel, or the image's luma scaled to it)."""

from __future__ import annotations

import numpy as np

from ...errors import InputError, NoBeamError
from .settings import _PRESET_WEIGHTS


# =================================================================================================
# signals
# =================================================================================================
def _colour_signals(img: np.ndarray, cfg: dict, path: str) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Detection signal, localisation signal (both float32 H x W) and the localisation channels.

    Parameters
    ----------
    img : ndarray, (H, W, 3) or (H, W), linear
    cfg : dict
        The ``extract`` section (:func:`~.settings.extract_config`).
    path : str
        File name for messages.

    With ``extract.localise = "luma"`` (any colour setting but ``hue``) the localisation signal is
    the image's luma (:func:`_luma_signal`) instead of the laser's channel.  A JPEG keeps the luma
    Y' at full resolution and quantises it finely; a saturated laser colour's own channel is, in
    part, chroma (``G' = Y' - 0.344 Cb - 0.714 Cr``), subsampled 2 x 2 and coarsely quantised,
    which blurs a thin beam's profile (docs/extraction.md, "A beam that splits").

    Returns
    -------
    det, loc : ndarray
    loc_channels : list of int
        The channels whose clipping makes a localisation pixel unusable (:func:`_saturation`).
    """
    color = cfg["color"]
    if img.ndim == 2 or img.shape[2] == 1:
        g = img if img.ndim == 2 else img[:, :, 0]
        if color not in ("white",) and not (color == "weights"):
            raise InputError(f"{path}: extract.color = '{color}' needs a colour image, but this image is greyscale; "
                             "use extract.color = 'white'.")
        return g.astype(np.float32), g.astype(np.float32), [0]
    if color == "hue":
        hsv_h = _hue_deg(img)
        d = np.abs(((hsv_h - float(cfg["hue_deg"])) + 180.0) % 360.0 - 180.0)
        chroma = img.max(axis=2) - img.min(axis=2)
        wgt = np.exp(-0.5 * (d / float(cfg["hue_tolerance_deg"])) ** 2).astype(np.float32)
        det = chroma * wgt
        loc = img.max(axis=2)
        return det.astype(np.float32), loc.astype(np.float32), [0, 1, 2]
    if color == "weights":
        wd = np.asarray(cfg["channel_weights"], np.float32)
        wl = wd
    else:
        wd, wl = (np.asarray(w, np.float32) for w in _PRESET_WEIGHTS[color])
    det = img[:, :, 0] * wd[0] + img[:, :, 1] * wd[1] + img[:, :, 2] * wd[2]
    loc = img[:, :, 0] * wl[0] + img[:, :, 1] * wl[1] + img[:, :, 2] * wl[2]
    if cfg.get("localise", "channel") == "luma":
        loc = _luma_signal(img, loc, det)
    return det.astype(np.float32), loc.astype(np.float32), [i for i in range(3) if wl[i] > 0]


def _luma_signal(img: np.ndarray, channel: np.ndarray, det: np.ndarray) -> np.ndarray:
    """A JPEG's luma (BT.601 Y' of the sRGB values, as JFIF codes it), linearised and scaled to
    the laser ``channel``'s level on the beam, so that the profile fit's amplitude keeps its
    meaning (the centerline's ``intensity``, which :mod:`pipeline.infer.photo_offset` matches the
    model's exposure to).  The scale is the median ratio of ``channel`` to the linearised luma at
    the beam's pixels (``det`` over half its 99.9th percentile), leaving out clipped ones; 1 when
    there are fewer than 10 of them.  Meant for sRGB-encoded photos (a JPEG); a linear image has no
    subsampled chroma to avoid, and the sRGB curve is applied to it after scaling it into [0, 1]."""
    from ...imageio import linear_to_srgb, srgb_to_linear
    # the sRGB curve is for values in [0, 1]: a linear render's radiance (any scale) is brought
    # there first (the scale below undoes it); a decoded 8-bit image already is
    norm = max(1.0, float(np.max(img)))
    s = linear_to_srgb(np.clip(img / norm, 0.0, 1.0))
    y = srgb_to_linear(0.299 * s[:, :, 0] + 0.587 * s[:, :, 1] + 0.114 * s[:, :, 2])
    beam = (det >= 0.5 * float(np.percentile(det, 99.9))) & (det > 0) & (channel < 0.95 * norm) & (y > 1e-6)
    scale = float(np.median(channel[beam] / y[beam])) if int(beam.sum()) >= 10 else 1.0
    return (y * scale).astype(np.float32)


def _hue_deg(img: np.ndarray) -> np.ndarray:
    mx = img.max(axis=2)
    mn = img.min(axis=2)
    c = np.maximum(mx - mn, 1e-12)
    r, g, b = img[:, :, 0], img[:, :, 1], img[:, :, 2]
    h = np.where(mx == r, ((g - b) / c) % 6.0, np.where(mx == g, (b - r) / c + 2.0, (r - g) / c + 4.0))
    return (60.0 * h).astype(np.float32)


def _saturation(img: np.ndarray, meta: dict, cfg: dict, loc_channels: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """Clipped pixels: in any localisation channel (``sat_loc``) and in every channel (``sat_all``,
    a white-saturated spot)."""
    from ...imageio import srgb_to_linear
    H, W = img.shape[:2]
    sat_val = float(meta.get("saturation", np.inf))
    if not np.isfinite(sat_val):
        return np.zeros((H, W), bool), np.zeros((H, W), bool)
    level = float(cfg["saturation_level"])
    thr = float(srgb_to_linear(level)) * sat_val if meta.get("encoding") == "srgb" else level * sat_val
    chans = img if img.ndim == 3 else img[:, :, None]
    sat_loc = np.zeros((H, W), bool)
    for c in loc_channels:
        sat_loc |= chans[:, :, c] >= thr
    return sat_loc, np.all(chans >= thr, axis=2)


def _check_colour(img: np.ndarray, sig: np.ndarray, f: int, s_r: float, cfg: dict, source: str) -> tuple[float, float]:
    """Refuse an image in which the colour setting finds no beam; returns the colour ratio and the pixel noise.

    Nothing matches when no pixel of the work-resolution signal ``sig`` stands out of the noise,
    or when the selected colour is a small part of the image's brightest features (a red setting
    on a green beam only sees demosaicing fringes and JPEG chroma errors).
    """
    import math

    import cv2

    from .background import _background, _robust_sigma
    wh, ww = sig.shape
    noise_pix = max(_robust_sigma((sig[:, 1:] - sig[:, :-1])[::2, ::2].ravel()) / math.sqrt(2.0), 1e-12)
    smooth = cv2.GaussianBlur(sig, (0, 0), s_r)
    noise_smooth = max(_robust_sigma(smooth[::3, ::3].ravel()), 1e-3 * float(np.abs(smooth).max()), 1e-12)
    strong = smooth > float(cfg["min_snr"]) * noise_smooth
    n_strong = int(strong.sum())
    bright = (img.max(axis=2) if img.ndim == 3 else img)
    bright_w = cv2.resize(bright, (ww, wh), interpolation=cv2.INTER_AREA) if f > 1 else bright
    bright_s = cv2.GaussianBlur(bright_w - _background(bright_w, float(cfg["background_scale_px"]) / f), (0, 0), s_r)
    peak_sel = float(np.percentile(smooth, 99.99))
    peak_all = float(np.percentile(bright_s, 99.99))
    colour_ratio = peak_sel / peak_all if peak_all > 0 else 0.0
    if n_strong < 4 * s_r * s_r or float(smooth.max()) <= 0 or colour_ratio < 0.15:
        # exit 3, not 2: a black, white or noise photo is a photo without a beam; the colour is
        # suggested only where something bright of another colour is in the image
        other = colour_ratio < 0.15 and peak_all > float(cfg["min_snr"]) * noise_smooth
        raise NoBeamError(
            f"{source}: no laser beam found: no pixel has a significant "
            f"{cfg['color'] if cfg['color'] not in ('weights', 'hue') else 'selected-colour'} signal "
            f"(extract.color = '{cfg['color']}')"
            + ("; the image's brightest features are another colour: set extract.color to the laser's colour."
               if other else "."))
    return colour_ratio, noise_pix

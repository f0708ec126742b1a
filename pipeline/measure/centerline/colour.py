"""Step 1, colour: the detection signal (the laser colour's excess over the other channels) and the
localisation signal (the laser's own channel)."""

from __future__ import annotations

import numpy as np

from ...errors import InputError
from .settings import _PRESET_WEIGHTS


# =================================================================================================
# signals
# =================================================================================================
def _colour_signals(img: np.ndarray, cfg: dict, path: str) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Detection signal, localisation signal (both float32 H x W) and the localisation channels."""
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
    return det.astype(np.float32), loc.astype(np.float32), [i for i in range(3) if wl[i] > 0]


def _hue_deg(img: np.ndarray) -> np.ndarray:
    mx = img.max(axis=2)
    mn = img.min(axis=2)
    c = np.maximum(mx - mn, 1e-12)
    r, g, b = img[:, :, 0], img[:, :, 1], img[:, :, 2]
    h = np.where(mx == r, ((g - b) / c) % 6.0, np.where(mx == g, (b - r) / c + 2.0, (r - g) / c + 4.0))
    return (60.0 * h).astype(np.float32)

"""Step 2, background: median of block means, subtracted from the detection signal; robust noise levels."""

from __future__ import annotations

import cv2
import numpy as np


def _robust_sigma(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return 0.0
    med = np.median(x)
    return float(1.4826 * np.median(np.abs(x - med)))


def _background(sig: np.ndarray, scale_px: float) -> np.ndarray:
    """Ambient background: median of block means (blocks ~scale/4), bilinearly interpolated back.

    A median over 5 x 5 blocks ignores a thin beam (it fills a few blocks of 25) and follows a
    smooth gradient; the profile fit's linear background takes what is left locally.
    """
    h, w = sig.shape
    b = max(2, int(round(scale_px / 4.0)))
    sh, sw = max(3, h // b), max(3, w // b)
    small = cv2.resize(sig, (sw, sh), interpolation=cv2.INTER_AREA)
    med = cv2.medianBlur(small.astype(np.float32), 5)
    return cv2.resize(med, (w, h), interpolation=cv2.INTER_LINEAR)


def _work_signal(det: np.ndarray, cfg: dict) -> tuple[int, np.ndarray, float]:
    """The detection signal on the work image (at most ``work_max_pixels``), background removed.

    Returns the integer downscale ``f``, the signal and the ridge scale (work px).
    """
    import math
    H, W = det.shape
    f = max(1, math.ceil(math.sqrt(H * W / float(cfg["work_max_pixels"]))))
    wh, ww = H // f, W // f
    det_w = cv2.resize(det, (ww, wh), interpolation=cv2.INTER_AREA) if f > 1 else det.copy()
    bg = _background(det_w, float(cfg["background_scale_px"]) / f)
    return f, det_w - bg, max(1.0, float(cfg["beam_sigma_px"]) / f)

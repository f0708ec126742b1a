"""From rendered radiance to what a person or a camera gives: sRGB tone mapping (the preview with
the tank drawn in is :mod:`pipeline.render.preview`), and a photo-like JPEG with the defects
extraction must survive (shot and read noise, a Bayer mosaic and its demosaicing, a saturated
beam core, JPEG compression, EXIF capture time)."""

from __future__ import annotations

import datetime as _dt
import io

import cv2
import numpy as np
from PIL import Image

from ..atomic import atomic_path
from ..imageio import linear_to_srgb


def auto_exposure(rgb: np.ndarray, white: float = 0.9, percentile: float = 99.95) -> float:
    """Scale that maps the bright end of the image (a robust maximum) to ``white``."""
    lum = rgb.max(axis=-1)
    ref = np.percentile(lum, percentile)
    if not np.isfinite(ref) or ref <= 0:
        ref = lum.max() if lum.max() > 0 else 1.0
    return white / ref


def to_srgb8(rgb: np.ndarray, exposure: float | None = None) -> np.ndarray:
    """Tone-map linear radiance to 8-bit sRGB (clip after exposure)."""
    k = auto_exposure(rgb) if exposure is None else exposure
    return (np.clip(linear_to_srgb(np.clip(rgb * k, 0, 1)), 0, 1) * 255 + 0.5).astype(np.uint8)


def photo_like(rgb: np.ndarray, cfg: dict) -> np.ndarray:
    """Simulate a camera: returns an 8-bit sRGB image (before JPEG compression).

    The exposure puts the brightest beam pixel at ``photo.saturation`` times the full well, so a
    value above 1 clips the core like an over-exposed photo.
    """
    p = cfg["photo"]
    rng = np.random.default_rng(p["seed"])
    full_well = p["full_well"]
    peak = np.percentile(rgb.max(axis=-1), 99.99)
    gain = p["saturation"] * full_well / max(peak, 1e-30)
    e = rgb * gain + p["ambient"] * full_well  # electrons, plus a dim room's ambient light
    return sensor(e, p, rng)


def sensor(e: np.ndarray, p: dict, rng: np.random.Generator | None) -> np.ndarray:
    """The sensor after the exposure: ``e`` (H, W, 3) electrons through an RGGB Bayer mosaic, shot
    and read noise (none if ``rng`` is None), clipped at ``p["full_well"]``, quantised to 16 bits,
    demosaiced by OpenCV, to 8-bit sRGB. :func:`photo_like` and the image-offset model of the fit
    (:mod:`pipeline.infer.photo_offset`) share it, so the model's pixels clip as the photo's do."""
    full_well = p["full_well"]
    H, W, _ = e.shape
    mosaic = np.empty((H, W))
    # RGGB: R at (even, even), G at (even, odd) and (odd, even), B at (odd, odd)
    mosaic[0::2, 0::2] = e[0::2, 0::2, 0]
    mosaic[0::2, 1::2] = e[0::2, 1::2, 1]
    mosaic[1::2, 0::2] = e[1::2, 0::2, 1]
    mosaic[1::2, 1::2] = e[1::2, 1::2, 2]
    if rng is not None:
        mosaic = rng.poisson(np.clip(mosaic, 0, None)).astype(float) + rng.normal(0, p["read_noise"], mosaic.shape)
    raw = np.clip(mosaic / full_well, 0, 1)
    raw16 = (raw * 65535 + 0.5).astype(np.uint16)
    # OpenCV names Bayer codes by the second row's 2nd and 3rd pixels: our RGGB is its "BG"
    bgr = cv2.demosaicing(raw16, cv2.COLOR_BayerBG2BGR)
    lin = bgr[..., ::-1].astype(np.float64) / 65535.0
    return (np.clip(linear_to_srgb(lin), 0, 1) * 255 + 0.5).astype(np.uint8)


def jpeg_bytes(img8: np.ndarray, quality: int, exif: bytes | None = None) -> bytes:
    """``img8`` (H, W, 3) 8-bit sRGB as a JPEG at ``quality`` (Pillow, as :func:`write_photo`)."""
    buf = io.BytesIO()
    kw = {"exif": exif} if exif is not None else {}
    Image.fromarray(img8).save(buf, format="JPEG", quality=int(quality), **kw)
    return buf.getvalue()


def write_photo(path, rgb: np.ndarray, cfg: dict) -> None:
    """Write the photo-like JPEG at ``photo.jpeg_quality`` with EXIF DateTimeOriginal."""
    exif = Image.Exif()
    t = cfg["photo"]["capture_time"]
    stamp = _dt.datetime.fromisoformat(t).strftime("%Y:%m:%d %H:%M:%S")
    exif[0x0132] = stamp  # DateTime
    exif.get_ifd(0x8769)[0x9003] = stamp  # DateTimeOriginal
    data = jpeg_bytes(photo_like(rgb, cfg), cfg["photo"]["jpeg_quality"], exif.tobytes())
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)

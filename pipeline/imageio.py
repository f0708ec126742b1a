"""Read photos and renders as linear float32 images; read and write OpenEXR with JSON headers.

Every reader returns *linear* intensities scaled so that the sensor's full scale is 1.0, with the
channels in R, G, B order (never OpenCV's BGR):

* OpenEXR (``.exr``): linear float as stored (full scale unbounded), channels ``R, G, B``
  (or ``Y`` / a single channel -> H x W).
* 8-bit PNG / TIFF and JPEG: assumed sRGB-encoded (what cameras and phones write) and decoded with
  the exact sRGB transfer function (IEC 61966-2-1): ``c/12.92`` for ``c <= 0.04045``, else
  ``((c + 0.055)/1.055)**2.4``.
* 16-bit PNG / TIFF: assumed already linear (the usual output of RAW converters asked for linear
  16-bit); scaled by 1/65535.  Float TIFF: taken as is.
* Camera RAW (DNG, CR2, CR3, NEF, ARW, RAF, ORF, RW2): demosaiced by ``rawpy`` (LibRaw) to linear
  16-bit with the camera white balance and no auto-brightening; optional extra ``rrte[raw]``.

The EXIF orientation tag is *not* applied: pixel coordinates stay sensor coordinates, the same
for the calibration photos and the experiment photos; it is reported as ``exif_orientation``.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .atomic import atomic_path
from .errors import InputError

#: images with more pixels are refused from their header, before decoding (a 96-MP JPEG decodes to
#: ~2 GB of float32); the largest common sensors have 102 MP. The environment variable
#: ``RRTE_MAX_PIXELS`` sets another limit.
DEFAULT_MAX_PIXELS = 110_000_000
RAW_SUFFIXES = {".dng", ".cr2", ".cr3", ".nef", ".arw", ".raf", ".orf", ".rw2", ".pef", ".srw"}
JPEG_SUFFIXES = {".jpg", ".jpeg", ".jpe"}
CV_SUFFIXES = {".png", ".tif", ".tiff"}


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """Exact sRGB EOTF (IEC 61966-2-1) on values in [0, 1]."""
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """Inverse of :func:`srgb_to_linear` (sRGB OETF) on values in [0, 1]."""
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


_SRGB_LUT8 = srgb_to_linear(np.arange(256) / 255.0).astype(np.float32)


# -- EXIF -----------------------------------------------------------------------------------------
def _parse_exif_time(value: Any, offset: Any = None, subsec: Any = None) -> _dt.datetime | None:
    if not value:
        return None
    text = value.decode(errors="ignore") if isinstance(value, bytes) else str(value)
    text = text.strip().strip("\x00")
    try:
        t = _dt.datetime.strptime(text[:19], "%Y:%m:%d %H:%M:%S")
    except ValueError:
        return None
    if subsec:
        digits = "".join(ch for ch in str(subsec) if ch.isdigit())
        if digits:
            t = t.replace(microsecond=int((digits + "000000")[:6]))
    if offset:
        try:
            sign = -1 if str(offset).strip()[0] == "-" else 1
            hh, mm = str(offset).strip().lstrip("+-").split(":")
            t = t.replace(tzinfo=_dt.timezone(sign * _dt.timedelta(hours=int(hh), minutes=int(mm))))
        except (ValueError, IndexError):
            pass
    return t


def read_exif(path: str | os.PathLike) -> dict[str, Any]:
    """EXIF capture time and orientation via Pillow; empty values where absent or unreadable.

    Returns
    -------
    dict
        ``capture_time`` (datetime or None; DateTimeOriginal with SubSecTimeOriginal and
        OffsetTimeOriginal when present, else DateTime), ``exif_orientation`` (int or None),
        ``camera_model`` (str or None).
    """
    out: dict[str, Any] = {"capture_time": None, "exif_orientation": None, "camera_model": None}
    try:
        with _pillow().open(path) as im:
            exif = im.getexif()
            sub = exif.get_ifd(0x8769) if exif else {}
            out["capture_time"] = (_parse_exif_time(sub.get(0x9003), sub.get(0x9011), sub.get(0x9291))
                                   or _parse_exif_time(exif.get(0x0132), sub.get(0x9010), sub.get(0x9290)))
            out["exif_orientation"] = exif.get(0x0112)
            model = exif.get(0x0110)
            out["camera_model"] = str(model).strip("\x00 ") if model else None
    except Exception:  # noqa: BLE001 -- EXIF is optional metadata; a missing or odd block is not an error
        pass
    return out


def _pillow():
    """Pillow's ``Image``, its own decompression-bomb check off: :func:`read_image` checks the size
    from the header against its own limit before anything is decoded (Pillow's would only warn)."""
    from PIL import Image
    Image.MAX_IMAGE_PIXELS = None
    return Image


def max_pixels() -> int:
    """The pixel limit of :func:`read_image`: ``RRTE_MAX_PIXELS`` or :data:`DEFAULT_MAX_PIXELS`."""
    text = os.environ.get("RRTE_MAX_PIXELS", "").strip()
    if not text:
        return DEFAULT_MAX_PIXELS
    try:
        value = int(float(text))
    except ValueError:
        value = 0
    if value < 1:
        raise InputError(f"RRTE_MAX_PIXELS = {text[:80]!r} must be a positive number of pixels.")
    return value


def header_size(path: str | os.PathLike) -> tuple[int, int] | None:
    """``(width, height)`` from the image file's header without decoding it; None if not known
    (camera RAW, or a header the readers below will refuse anyway)."""
    path = Path(path)
    suffix = path.suffix.lower()
    try:
        if suffix == ".exr":
            import OpenEXR
            with OpenEXR.File(str(path), header_only=True) as f:
                (x0, y0), (x1, y1) = f.header()["dataWindow"]
            return int(x1 - x0 + 1), int(y1 - y0 + 1)
        if suffix in JPEG_SUFFIXES or suffix in CV_SUFFIXES:
            with _pillow().open(path) as im:
                return tuple(int(v) for v in im.size)
    except Exception:  # noqa: BLE001 -- an unreadable header is reported by the decoder that follows
        return None
    return None


def _check_size(path: Path, size: tuple[int, int] | None, expect_size: tuple[int, int] | None) -> None:
    if size is not None and expect_size is not None and tuple(size) != tuple(expect_size):
        raise InputError(f"{path}: image is {size[0]}x{size[1]} px but camera.width x camera.height is "
                         f"{expect_size[0]}x{expect_size[1]}.")


def _check_pixels(path: Path, size: tuple[int, int] | None, limit: int | None) -> None:
    limit = max_pixels() if limit is None else limit
    if size is not None and size[0] * size[1] > limit:
        w, h = size
        raise InputError(f"{path}: image is {w}x{h} px ({w * h / 1e6:.0f} MP), more than the limit of "
                         f"{limit / 1e6:g} MP; set RRTE_MAX_PIXELS to read larger images.")


# -- readers --------------------------------------------------------------------------------------
def _to_rgb(img: np.ndarray) -> np.ndarray:
    if img.ndim == 3:
        if img.shape[2] == 4:
            img = img[:, :, :3]
        if img.shape[2] == 3:
            img = img[:, :, ::-1]
        elif img.shape[2] == 1:
            img = img[:, :, 0]
        else:
            raise ValueError(f"{img.shape[2]} channels")
    return np.ascontiguousarray(img)


def _decode_integer(img: np.ndarray, path: Path) -> tuple[np.ndarray, dict[str, Any]]:
    if img.dtype == np.uint8:
        return _SRGB_LUT8[img], {"encoding": "srgb", "bit_depth": 8}
    if img.dtype == np.uint16:
        return (img.astype(np.float32) / np.float32(65535.0)), {"encoding": "linear", "bit_depth": 16}
    if img.dtype in (np.float32, np.float64):
        return img.astype(np.float32), {"encoding": "linear", "bit_depth": 32}
    raise InputError(f"{path}: unsupported pixel type {img.dtype}; expected 8- or 16-bit integers or float.")


def _read_jpeg(path: Path) -> tuple[np.ndarray, dict[str, Any]]:
    Image = _pillow()
    try:
        # Pillow refuses truncated files (ImageFile.LOAD_TRUNCATED_IMAGES is False), which OpenCV
        # would silently fill with grey.
        with Image.open(path) as im:
            im.load()
            if im.mode not in ("RGB", "L"):
                im = im.convert("RGB")
            arr = np.asarray(im)
    except Exception as exc:  # noqa: BLE001 -- any decoder failure is a bad input file
        raise InputError(f"{path}: cannot decode JPEG ({exc.__class__.__name__}: {exc}).") from None
    lin, meta = _decode_integer(arr, path)
    meta["format"] = "jpeg"
    return lin, meta


def _read_cv(path: Path) -> tuple[np.ndarray, dict[str, Any]]:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"{path}: cannot decode the image (corrupt, truncated or not a {path.suffix.lstrip('.').upper()} file).")
    try:
        img = _to_rgb(img)
    except ValueError as exc:
        raise InputError(f"{path}: unsupported channel layout ({exc}).") from None
    lin, meta = _decode_integer(img, path)
    meta["format"] = {".png": "png", ".tif": "tiff", ".tiff": "tiff"}[path.suffix.lower()]
    return lin, meta


def _read_raw(path: Path) -> tuple[np.ndarray, dict[str, Any]]:
    try:
        import rawpy  # optional extra: rrte[raw]
    except ImportError:
        raise InputError(f"{path}: reading camera RAW files needs the optional 'rawpy' package; "
                         "install it with: pip install 'rrte[raw]'.") from None
    try:
        with rawpy.imread(str(path)) as raw:
            rgb = raw.postprocess(gamma=(1, 1), no_auto_bright=True, output_bps=16, use_camera_wb=True,
                                  output_color=rawpy.ColorSpace.sRGB, user_flip=0)
    except Exception as exc:  # noqa: BLE001 -- LibRaw raises several types for bad files
        raise InputError(f"{path}: cannot decode camera RAW ({exc.__class__.__name__}).") from None
    return rgb.astype(np.float32) / np.float32(65535.0), {"encoding": "linear", "bit_depth": 16, "format": "raw"}


def read_exr(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Read an OpenEXR file's channels and its string header attributes.

    Returns
    -------
    channels : dict[str, ndarray]
        Each channel as an H x W float32 array.
    header_attrs : dict[str, str]
        Every string-valued header attribute (the renderer stores JSON documents there).
    """
    import OpenEXR
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: file not found.")
    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            # Copy inside the context: the File's header dict is emptied when the file closes.
            attrs = {str(k): str(v) for k, v in f.header().items() if isinstance(v, str)}
            chans = {name: np.array(ch.pixels, dtype=np.float32) for name, ch in f.channels().items()}
    except Exception as exc:  # noqa: BLE001 -- OpenEXR raises RuntimeError/ValueError variants
        raise InputError(f"{path}: cannot read OpenEXR ({exc.__class__.__name__}: {str(exc).splitlines()[0] if str(exc) else 'corrupt file'}).") from None
    return chans, attrs


def write_exr(path: str | os.PathLike, channels: dict[str, np.ndarray],
              header_attrs: dict[str, str] | None = None) -> None:
    """Write float32 channels and string header attributes to an OpenEXR file, atomically.

    Parameters
    ----------
    path : path
        Output ``.exr`` file.
    channels : dict[str, ndarray]
        Channel name -> H x W array (stored as 32-bit float, ZIP compression); all the same shape.
    header_attrs : dict[str, str], optional
        Extra header attributes; values must be strings (use ``json.dumps`` for structures).
    """
    import OpenEXR
    if not channels:
        raise InputError(f"{path}: no channels to write.")
    shapes = {np.shape(v) for v in channels.values()}
    if len(shapes) != 1 or len(next(iter(shapes))) != 2:
        raise InputError(f"{path}: all channels must be 2-D arrays of one shape, got {sorted(shapes)}.")
    header: dict[str, Any] = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    for key, value in (header_attrs or {}).items():
        if not isinstance(key, str) or not isinstance(value, str):
            raise InputError(f"{path}: header attribute {key!r} must be a string (JSON-encode structures).")
        if key in {"channels", "compression", "dataWindow", "displayWindow", "lineOrder",
                   "pixelAspectRatio", "screenWindowCenter", "screenWindowWidth", "type"}:
            raise InputError(f"{path}: header attribute {key!r} is reserved by OpenEXR.")
        header[key] = value
    data = {name: np.ascontiguousarray(arr, dtype=np.float32) for name, arr in channels.items()}
    with atomic_path(path) as tmp:
        with OpenEXR.File(header, data) as f:
            f.write(str(tmp))


def _read_exr_image(path: Path) -> tuple[np.ndarray, dict[str, Any]]:
    chans, attrs = read_exr(path)
    if all(c in chans for c in "RGB"):
        img = np.stack([chans["R"], chans["G"], chans["B"]], axis=-1)
    elif "Y" in chans:
        img = chans["Y"]
    elif len(chans) == 1:
        img = next(iter(chans.values()))
    else:
        raise InputError(f"{path}: EXR has no R, G, B or Y channels (found {', '.join(sorted(chans))}).")
    meta: dict[str, Any] = {"encoding": "linear", "bit_depth": 32, "format": "exr", "exr_header": attrs,
                            "exr_channels": sorted(chans)}
    meta["capture_time"] = _parse_exif_time(attrs.get("capDate"))
    return np.ascontiguousarray(img, dtype=np.float32), meta


def read_image(path: str | os.PathLike, *, expect_size: tuple[int, int] | None = None,
               limit: int | None = None) -> tuple[np.ndarray, dict[str, Any]]:
    """Read a photo or render as linear float32.

    Parameters
    ----------
    path : path
        EXR, PNG, TIFF, JPEG or camera RAW file.
    expect_size : (width, height), optional
        The camera's image size; another size in the header is refused before decoding.
    limit : int, optional
        Largest number of pixels (default :func:`max_pixels`), checked from the header.

    Returns
    -------
    image : ndarray, float32, H x W x 3 (R, G, B) or H x W
        Linear intensities; full scale 1.0 for integer formats.
    metadata : dict
        ``format``, ``encoding`` (``'srgb'`` or ``'linear'`` as stored), ``bit_depth``,
        ``saturation`` (linear value at which the sensor/encoding clips; ``inf`` for EXR),
        ``capture_time`` (datetime or None), ``exif_orientation``, ``camera_model``, and for EXR
        ``exr_header`` (string attributes) and ``exr_channels``.

    Raises
    ------
    InputError
        Missing, corrupt or unsupported file; another size than ``expect_size``; over the limit.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: image file not found.")
    size = header_size(path)
    _check_size(path, size, expect_size)
    _check_pixels(path, size, limit)
    suffix = path.suffix.lower()
    if suffix == ".exr":
        img, meta = _read_exr_image(path)
        meta["saturation"] = float("inf")
        meta.setdefault("exif_orientation", None)
        meta.setdefault("camera_model", None)
        _check_size(path, (img.shape[1], img.shape[0]), expect_size)
        return img, meta
    if suffix in JPEG_SUFFIXES:
        img, meta = _read_jpeg(path)
    elif suffix in CV_SUFFIXES:
        img, meta = _read_cv(path)
    elif suffix in RAW_SUFFIXES:
        img, meta = _read_raw(path)
    else:
        raise InputError(f"{path}: unsupported image type '{suffix}'; use EXR, PNG, TIFF, JPEG or camera RAW.")
    meta["saturation"] = float("inf") if meta["bit_depth"] == 32 else 1.0
    meta.update(read_exif(path))
    _check_size(path, (img.shape[1], img.shape[0]), expect_size)  # RAW: no header size
    return img, meta


def header_json(attrs: dict[str, str], key: str, path: str | os.PathLike = "<exr>") -> Any:
    """Decode one JSON header attribute written by the renderer (InputError if absent or invalid)."""
    if key not in attrs:
        raise InputError(f"{path}: EXR header has no '{key}' attribute.")
    try:
        return json.loads(attrs[key])
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: EXR header attribute '{key}' is not valid JSON ({exc.msg}).") from None

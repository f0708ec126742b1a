"""Output: the centerline CSV and its JSON sidecar, the overlay PNG, and the ``rrte extract`` command."""

from __future__ import annotations

import argparse
import datetime as _dt
import hashlib
import io
import json
import math
import os
from pathlib import Path

import cv2
import numpy as np

from ... import __version__
from ...atomic import atomic_path, check_writable, write_text
from ...config import experiment_record
from ...errors import InputError, NoBeamError
from ...imageio import linear_to_srgb, read_image
from ...optics.camera import camera_from_config
from .extract import extract
from .guide import guide_from_fit, guide_from_prior
from .path import predict_beam_geometry
from .result import FLAG_INVALID, FLAG_NAMES, FLAG_PREDICTED, FLAG_UNRESOLVED, Centerline
from .settings import extract_config


# =================================================================================================
# outputs: CSV, JSON sidecar, overlay
# =================================================================================================
def _sha256(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def write_centerline_csv(path: str | os.PathLike, cl: Centerline) -> None:
    """Write the centerline CSV (header row, one row per point), atomically."""
    rows = cl.rows()
    buf = io.StringIO()
    buf.write(",".join(Centerline.COLUMNS) + "\n")
    for r in rows:
        vals = [str(int(r[0]))] + [f"{v:.6f}" if np.isfinite(v) else "nan" for v in r[1:-1]] + [str(int(r[-1]))]
        buf.write(",".join(vals) + "\n")
    write_text(path, buf.getvalue())


def read_centerline_csv(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a centerline CSV into a dict of columns."""
    try:
        data = np.genfromtxt(path, delimiter=",", names=True, dtype=float)
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: cannot read centerline CSV ({exc}).") from None
    data = np.atleast_1d(data)
    return {name: np.asarray(data[name]) for name in data.dtype.names}


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (_dt.datetime, _dt.date)):
        return x.isoformat()
    if isinstance(x, Path):
        return str(x)
    return x


def draw_overlay(image: np.ndarray, cl: Centerline | None, max_width: int = 2400) -> np.ndarray:
    """8-bit BGR overlay: the image, the centerline (green: valid, red: flagged invalid, orange and
    tagged ``streaks``: where the guide predicts the image cannot localise the beam), the rejected
    candidates (coloured by reason) and the masks (blue), with a legend."""
    img = np.asarray(image, np.float32)
    g = img if img.ndim == 3 else np.repeat(img[:, :, None], 3, axis=2)
    scale = float(np.percentile(g, 99.7)) or 1.0
    base = np.round(linear_to_srgb(np.clip(g / scale, 0, 1)) * 255).astype(np.uint8)[:, :, ::-1]
    H, W = base.shape[:2]
    z = min(1.0, max_width / W)
    if z < 1.0:
        base = cv2.resize(base, (int(W * z), int(H * z)), interpolation=cv2.INTER_AREA)
    out = (0.6 * base).astype(np.uint8)
    sh = 4  # fixed-point sub-pixel drawing

    def pl(pts, color, thick=1):
        if pts is None or len(pts) < 2:
            return
        pts = np.asarray(pts)[np.all(np.isfinite(pts), axis=1)]
        if len(pts) < 2:
            return
        p = np.round(((np.asarray(pts) + 0.5) * z - 0.5) * (1 << sh)).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(out, [p], False, color, thick, cv2.LINE_AA, shift=sh)

    colours = {"straight": (255, 255, 0), "ghost": (0, 255, 255), "wide": (0, 140, 255), "curls": (0, 140, 255),
               "not on": (200, 200, 200), "not the": (255, 0, 255), "short": (120, 120, 120), "too short": (200, 200, 200),
               "off the": (80, 80, 255), "dropped": (255, 0, 128)}
    # the tag written beside each rejected segment, so the overlay says why per segment
    tags = {"straight": "line", "ghost": "ghost", "wide": "wide", "curls": "rim", "not on": "path", "not the": "grey",
            "too short": "short", "off the": "guide", "dropped": "drop"}
    legend = {}
    if cl is not None:
        for c in cl.candidates:
            if not c.reason:
                continue
            key = next((k for k in colours if c.reason.startswith(k)), "short")
            if key == "short":
                continue
            pl(c.points, colours[key], 1)
            mid = c.points[len(c.points) // 2]
            cv2.putText(out, tags[key], (int(round((mid[0] + 0.5) * z + 2)), int(round((mid[1] + 0.5) * z - 2))),
                        cv2.FONT_HERSHEY_PLAIN, 0.7, colours[key], 1, cv2.LINE_AA)
            # one legend line per kind of reason (the guide's says how far off the segment is: per segment)
            legend[tags[key] + ": " + (c.reason.split(":")[0] if key == "off the" else c.reason)] = colours[key]
        for name, poly in cl.masks:
            q = np.round(((np.asarray(poly) + 0.5) * z - 0.5) * (1 << sh)).astype(np.int32).reshape(-1, 1, 2)
            cv2.polylines(out, [q], True, (255, 80, 0), 1, cv2.LINE_AA, shift=sh)
            legend["masked: " + name] = (255, 80, 0)
        if len(cl.x):
            # 0 valid, 1 flagged, 2 flagged because the guide predicts the image cannot localise
            # the beam there: drawn apart, with a tag, so the overlay says why per stretch
            kind = np.where(cl.valid, 0, np.where((cl.flags & FLAG_UNRESOLVED) != 0, 2, 1))
            colour = {0: (0, 255, 0), 1: (0, 0, 255), 2: (0, 165, 255)}
            xy = np.column_stack([cl.x, cl.y])
            # draw runs of one kind, broken where the curve jumps (the bottom glass, an occluder)
            step = np.r_[0.0, np.hypot(*np.diff(xy, axis=0).T)]
            jump = step > 5.0 * max(float(np.nanmedian(step[1:])) if len(step) > 1 else 1.0, 0.5)
            start = 0
            tagged = np.full(2, np.inf)  # where the last tag went: runs close together share one
            for i in range(1, len(xy) + 1):
                if i == len(xy) or kind[i] != kind[start] or jump[i]:
                    first = start if (start == 0 or jump[start]) else start - 1
                    pl(xy[first:i], colour[kind[start]], 1)
                    mid = xy[(start + i) // 2]
                    if kind[start] == 2 and not np.hypot(*(mid - tagged)) < 40.0:
                        tagged = mid
                        at = (int(round((mid[0] + 0.5) * z + 2)), int(round((mid[1] + 0.5) * z + 10)))
                        cv2.putText(out, "streaks", at, cv2.FONT_HERSHEY_PLAIN, 0.7, colour[2], 1, cv2.LINE_AA)
                    start = i
            legend["centerline (valid)"] = colour[0]
            legend["centerline (flagged)"] = colour[1]
            if (kind == 2).any():
                legend["streaks: the guide predicts the image cannot localise the beam"] = colour[2]
    y = 18
    entries = list(legend.items())[:12]
    if entries:
        # a dark panel under the legend, as wide as its longest line: light colours stay readable
        # on a bright or grey image
        wmax = max(cv2.getTextSize(t, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)[0][0] for t, _ in entries)
        x1, y1 = min(out.shape[1], 16 + wmax), min(out.shape[0], y + 16 * len(entries) - 8)
        out[0:y1, 0:x1] = (0.3 * out[0:y1, 0:x1]).astype(np.uint8)
    for text, col in entries:
        cv2.putText(out, text, (8, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, col, 1, cv2.LINE_AA)
        y += 16
    if cl is None or not len(cl.x):
        cv2.putText(out, "NO LASER BEAM FOUND", (8, y + 10), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (0, 0, 255), 2, cv2.LINE_AA)
    return out


def write_overlay(path: str | os.PathLike, image: np.ndarray, cl: Centerline | None) -> None:
    """Write the overlay PNG atomically."""
    ov = draw_overlay(image, cl)
    with atomic_path(path) as tmp:
        ok, buf = cv2.imencode(".png", ov)
        if not ok:
            raise InputError(f"{path}: cannot encode the overlay PNG.")
        Path(tmp).write_bytes(buf.tobytes())


def extract_file(image_path: str | os.PathLike, config: dict, out_csv: str | os.PathLike,
                 overlay: str | os.PathLike | None = None, config_source: str | None = None,
                 guide: str | os.PathLike | None = None, guide_photo: int | None = None) -> Centerline:
    """Read an image, extract its centerline, write CSV + ``<csv>.json`` sidecar (+ overlay PNG).

    ``config`` is the full (validated) config dict; the ``extract``, ``camera`` and ``markers``
    sections are used.  Nothing is written but the overlay when no beam is found.
    """
    image_path = Path(image_path)
    check_writable(out_csv)
    sidecar_path = Path(str(out_csv)).with_suffix(Path(out_csv).suffix + ".json") if Path(out_csv).suffix != ".csv" \
        else Path(out_csv).with_suffix(".json")
    check_writable(sidecar_path)
    if overlay is not None:
        check_writable(overlay)
    cam_sec = config.get("camera")
    cam = camera_from_config(cam_sec, base_dir=Path(config_source).parent if config_source else None) \
        if cam_sec else None
    # the image's size is checked against the camera from its header, before it is decoded
    img, meta = read_image(image_path, expect_size=None if cam is None else (cam.width, cam.height))
    cfg = extract_config(config.get("extract"))
    pose_info = None
    markers_cfg = config.get("markers") or {}
    dictionary = markers_cfg.get("dictionary", "DICT_4X4_50")
    if cam is not None:
        if cam_sec.get("pose") == "markers":
            from ..markers import markers_from_config, solve_marker_pose
            mp = solve_marker_pose(img, cam, markers_from_config(markers_cfg), dictionary=dictionary,
                                   source=str(image_path))
            cam = cam.with_pose(mp.rvec, mp.tvec)
            pose_info = mp.to_dict()  # the fit reads the pose, its covariance and the corners from here
    entry, region, max_jump = None, None, None
    if cam is not None:
        geo = predict_beam_geometry(config, cam)
        if geo is not None:
            entry, region = (geo["entry_px"], geo["entry_dir"]), geo["region"]
            # a quarter more than the geometry's bound: the ridge ends short of the glass
            max_jump = None if geo["bottom_jump_px"] is None else 1.25 * geo["bottom_jump_px"]
    gd = None
    if guide is not None:
        # the prediction for this photo: its own time (capture time, or --guide-photo) and, with
        # camera.pose: markers, the pose just solved from its markers
        when = {"photo": guide_photo, "capture_time": meta.get("capture_time"), "pose": pose_info}
        if str(guide) == "prior":
            gd = guide_from_prior(config, **when)
            if gd is None:
                raise InputError(f"{config_source or 'config'}: --guide prior needs fit.parameters and a camera "
                                 "in front of the tank (the forward model predicts the beam from them).")
        else:
            gd = guide_from_fit(config, guide, **when)
    try:
        cl = extract(img, meta, cfg, cam, marker_dictionary=dictionary, source=str(image_path), entry=entry,
                     region=region, guide=gd, max_jump_px=max_jump)
    except NoBeamError as err:
        if overlay is not None:
            write_overlay(overlay, img, getattr(err, "centerline", None))
        raise
    sidecar = {
        "input": str(image_path), "input_sha256": _sha256(image_path),
        "software": {"name": "rrte", "version": __version__},
        "config": {"extract": cfg, "camera": cam_sec, "markers": markers_cfg or None},
        "config_file": config_source,
        "experiment": experiment_record(config),  # fit and sample refuse centerlines of another experiment
        "image": {"width": img.shape[1], "height": img.shape[0], "format": meta.get("format"),
                  "encoding": meta.get("encoding"), "bit_depth": meta.get("bit_depth"),
                  "capture_time": meta.get("capture_time"), "camera_model": meta.get("camera_model")},
        "camera": None if cam is None else {"K": cam.K.tolist(), "dist": cam.dist.tolist(), "rvec": cam.rvec.tolist(),
                                            "tvec": cam.tvec.tolist()},
        "pose_from_markers": pose_info,
        "columns": list(Centerline.COLUMNS),
        "units": "pixels of the input image; OpenCV convention: pixel (col,row) centre at (col,row)",
        "standard_errors": "sigma_perp_px is the standard error across the beam (along normal_x, normal_y); "
                           "sigma_x/y are its components; points are 1 step apart but windows overlap, so "
                           "neighbouring errors are correlated over about window_length_px",
        "flags": {str(k): v for k, v in FLAG_NAMES.items()}, "invalid_mask": FLAG_INVALID | FLAG_PREDICTED,
        "rejected_candidates": [{"reason": c.reason, "length_px": c.length,
                                 "start": c.points[0].tolist(), "end": c.points[-1].tolist()}
                                for c in cl.candidates if c.reason and c.reason != "short"],
        "masks": [name for name, _ in cl.masks],
        "info": cl.info,
    }
    write_centerline_csv(out_csv, cl)
    write_text(sidecar_path, json.dumps(_jsonable(sidecar), indent=1))
    if overlay is not None:
        write_overlay(overlay, img, cl)
    return cl


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``rrte extract``."""
    parser.add_argument("image", help="photo or render: EXR, PNG, TIFF, JPEG or camera RAW")
    parser.add_argument("-c", "--config", required=True, help="experiment config (YAML) with an 'extract' section")
    parser.add_argument("-o", "--output", required=True, help="centerline CSV to write (sidecar: same name, .json)")
    parser.add_argument("--overlay", help="PNG showing the image, the centerline and the rejected candidates")
    parser.add_argument("--guide", help="decide which segments are the beam by the physics: a fit result JSON of "
                        "'rrte fit' (its MAP curve), or 'prior' (the envelope of the config's fit.parameters priors)")
    parser.add_argument("--guide-photo", type=int, default=None,
                        help="index of this photo in the config's fit.times, for --guide (default: the photo's "
                        "capture time less fit.start_time when both are known, else 0)")


def command(args: argparse.Namespace) -> int:
    """Run ``rrte extract``; exit 0, or raise InputError (2) / NoBeamError (3)."""
    from ... import config as config_mod
    cfg = config_mod.load(args.config)
    cl = extract_file(args.image, cfg, args.output, overlay=args.overlay, config_source=str(args.config),
                      guide=args.guide, guide_photo=args.guide_photo)
    n_ok, n_pred = int(cl.valid.sum()), int(cl.predicted.sum())
    print(f"{args.output}: {n_ok} of {len(cl.x)} points measured ({n_pred} more predicted across gaps), "
          f"beam length {cl.s[-1]:.0f} px, median sigma_perp {np.nanmedian(cl.sigma_perp[cl.valid]):.3f} px")
    return 0

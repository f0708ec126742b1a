"""The config's ``extract`` section: defaults and validation (mirrors configs/schema_parts/camera_extract.json)."""

from __future__ import annotations

from typing import Any

from ...errors import InputError

# =================================================================================================
# configuration
# =================================================================================================
#: Defaults of the config's ``extract`` section (mirrors configs/schema_parts/camera_extract.json).
EXTRACT_DEFAULTS: dict[str, Any] = {
    "color": "green",
    "channel_weights": None,
    "hue_deg": 120.0,
    "hue_tolerance_deg": 30.0,
    "entry_side": "left",
    "entry_pixel": None,
    "beam_sigma_px": 2.0,
    "min_snr": 6.0,
    "min_length_px": 60.0,
    "background_scale_px": 64.0,
    "work_max_pixels": 2.0e6,
    "saturation_level": 0.98,
    "step_px": 1.0,
    "window_length_px": 3.0,
    "profile_halfwidth_sigma": 3.5,
    "localise": "channel",
    "min_relative_strength": 0.03,
    "straight_line_min_length_px": 0.0,
    "straight_line_tolerance_px": 0.75,
    "ghost_max_distance_px": 40.0,
    "ghost_max_intensity_ratio": 0.5,
    "max_gap_px": 40.0,
    "min_curvature_radius_px": 25.0,
    "mask_markers": True,
    "roi": None,
    "guide_sigmas": 4.0,
    "guide_min_px": 3.0,
    "keep": None,
    "drop": None,
}


_PRESET_WEIGHTS = {
    # detection: colour excess (a grey/white line cancels); localisation: the laser's own channel
    # (extract.localise = "luma": the luma instead; in a JPEG a saturated colour's channel is part
    # chroma, subsampled 2x and coarsely quantised: colour._colour_signals)
    "green": ((-0.5, 1.0, -0.5), (0.0, 1.0, 0.0)),
    "red": ((1.0, -0.5, -0.5), (1.0, 0.0, 0.0)),
    "blue": ((-0.5, -0.5, 1.0), (0.0, 0.0, 1.0)),
    "white": ((1 / 3, 1 / 3, 1 / 3), (1 / 3, 1 / 3, 1 / 3)),
}


def extract_config(section: dict | None) -> dict:
    """The ``extract`` section with defaults filled in; unknown keys are an error."""
    sec = dict(section or {})
    unknown = sorted(set(sec) - set(EXTRACT_DEFAULTS))
    if unknown:
        raise InputError(f"extract.{unknown[0]}: unknown key; allowed keys are {', '.join(sorted(EXTRACT_DEFAULTS))}.")
    out = dict(EXTRACT_DEFAULTS)
    out.update({k: v for k, v in sec.items() if v is not None or k in ("channel_weights", "entry_pixel", "roi", "keep", "drop")})
    if out["color"] not in ("green", "red", "blue", "white", "weights", "hue"):
        raise InputError(f"extract.color = {out['color']!r} must be one of green, red, blue, white, weights, hue.")
    if out["color"] == "weights" and (out["channel_weights"] is None or len(out["channel_weights"]) != 3):
        raise InputError("extract.channel_weights: extract.color = 'weights' needs three channel weights [r, g, b].")
    if out["localise"] not in ("channel", "luma"):
        raise InputError(f"extract.localise = {out['localise']!r} must be 'channel' or 'luma'.")
    if out["entry_side"] not in ("left", "right", "top", "bottom"):
        raise InputError(f"extract.entry_side = {out['entry_side']!r} must be one of left, right, top, bottom.")
    if out["beam_sigma_px"] <= 0:
        raise InputError("extract.beam_sigma_px: must be positive.")
    for key in ("keep", "drop"):
        polys = out[key]
        if polys is None:
            continue
        if not isinstance(polys, (list, tuple)):
            raise InputError(f"extract.{key}: must be a list of polygons, each a list of [x, y] pixel vertices.")
        for j, poly in enumerate(polys):
            ok = isinstance(poly, (list, tuple)) and len(poly) >= 3 and all(
                isinstance(v, (list, tuple)) and len(v) == 2 and all(isinstance(c, (int, float)) and not isinstance(c, bool)
                                                                   for c in v) for v in poly)
            if not ok:
                raise InputError(f"extract.{key}[{j}]: a polygon needs at least 3 vertices, each [x, y] in pixels.")
    return out

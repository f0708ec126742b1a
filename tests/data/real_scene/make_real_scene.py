"""Make the cluttered "real scene" test photo of issue 16 (run from the repository root):

    python tests/data/real_scene/make_real_scene.py              # scene.yaml, photo.jpg, truth.json
    python tests/data/real_scene/make_real_scene.py --scale 2    # the same at 1600 x 1000: *_x2.*

configs/bouncing_330.yaml rendered by ``rrte simulate`` at 800 x 500 px (fx 1500, 48 laser
sub-rays) with what surrounds a beam in a lab photo:

* a camera rotated off the look-at pose by yaw 3 deg, pitch -2 deg, roll 1.2 deg (``rvec_tvec``);
* a visible background (a soft checkerboard behind the tank: many straight edges) and ArUco
  markers on the front glass;
* the real bottom optics of the tracer: the beam refracts into the bottom glass, is totally
  reflected at its underside and re-enters the liquid ~2 cm on; the faint direct reflection at
  the liquid-glass interface is a Fresnel branch of the render;

and, composited onto the rendered radiance before the photo pipeline (Bayer, noise, saturated
core, JPEG 70; :func:`pipeline.render.photo.write_photo`), three things the renderer has no model
for:

* a steel ruler taped on the front glass across the falling leg (opaque, grey, with ticks);
* a window reflection: a bright, soft, white band across the rising leg (additive: the beam stays
  visible under it);
* a paper label with printed text beside the beam (opaque, white).

Written next to this script: ``scene.yaml`` (the config; its camera is the rotated pose),
``photo.jpg`` and ``truth.json``: the render's true main-branch centerline pieces (px,
``pieces``), the same with the stretches hidden by an opaque occluder (grown by three beam
sigmas: a profile there is cut) removed (``visible``), the other Fresnel branches (:func:`pipeline.measure.centerline.render_truth`), and the
occluders' polygons.  The truth comes from the render's ``truth.beam_px`` header (the refracting
projection of :mod:`pipeline.render.truth`).
"""

from __future__ import annotations

import json
import math
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np
import yaml

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[2]
sys.path.insert(0, str(ROOT))

from pipeline import cli, config  # noqa: E402
from pipeline.imageio import read_exr  # noqa: E402
from pipeline.measure.centerline import render_truth  # noqa: E402
from pipeline.optics.camera import look_at  # noqa: E402
from pipeline.render import photo  # noqa: E402

#: Image scale: 1 for the test photo (photo.jpg), 2 for the same scene at twice the resolution
#: (photo_x2.jpg: a ~2 cm jump through the bottom glass is ~100 px there), from ``--scale``.
Z = int(sys.argv[sys.argv.index("--scale") + 1]) if "--scale" in sys.argv else 1
SUFFIX = "" if Z == 1 else f"_x{Z}"
W, H, FX = 800 * Z, 500 * Z, 1500.0 * Z
YAW, PITCH, ROLL = 3.0, -2.0, 1.2  # degrees


def rotated_pose() -> tuple[list, list]:
    """rvec, tvec of the default look-at camera turned by yaw (about image y), pitch (image x) and
    roll (the optical axis), about its own centre."""
    cam = look_at([0.2, -0.6, 0.04], [0.2, 0.05, 0.04], fx=FX, width=W, height=H)
    R0 = cam.R
    y, p, r = (math.radians(a) for a in (YAW, PITCH, ROLL))
    Ry = np.array([[math.cos(y), 0, math.sin(y)], [0, 1, 0], [-math.sin(y), 0, math.cos(y)]])
    Rx = np.array([[1, 0, 0], [0, math.cos(p), -math.sin(p)], [0, math.sin(p), math.cos(p)]])
    Rz = np.array([[math.cos(r), -math.sin(r), 0], [math.sin(r), math.cos(r), 0], [0, 0, 1]])
    R = Rz @ Rx @ Ry @ R0
    rvec = cv2.Rodrigues(R)[0].ravel()
    tvec = -R @ cam.center
    return [float(v) for v in rvec], [float(v) for v in tvec]


def scene_config() -> dict:
    raw = yaml.safe_load((ROOT / "configs" / "bouncing_330.yaml").read_text())
    rvec, tvec = rotated_pose()
    raw["name"] = "real_scene" + SUFFIX
    raw["description"] = "bouncing_330 in a cluttered lab photo (issue 16 test scene)"
    raw["camera"] = {"width": W, "height": H, "fx": FX, "pose": "rvec_tvec", "rvec": rvec, "tvec": tvec}
    raw.setdefault("render", {}).update({"sub_rays": 48, "background": {
        "type": "checkerboard", "plane_y": 0.3, "origin": [-0.1, -0.05], "square": 0.02, "squares": [30, 12],
        "white": 0.06, "black": 0.004, "wall": 0.02, "edge_softness": 0.3}})
    raw["markers"] = {"dictionary": "DICT_4X4_50", "size": 0.012, "items": [
        {"id": 3, "center": [0.075, -0.005, 0.071]}, {"id": 7, "center": [0.29, -0.005, 0.071]}]}
    raw["photo"] = {"capture_time": "2024-03-02T09:00:00", "seed": 5}
    # priors like the shipped series' (for --guide prior and a fit's parameter set; not the truth's)
    raw["fit"] = {"parameters": {
        "D": {"prior": "loguniform", "lower": 1.5e-10, "upper": 2.0e-9, "scale": "log", "unit": "m^2/s"},
        "sigma0": {"prior": "uniform", "lower": 0.0002, "upper": 0.008, "unit": "m"},
        "h0": {"prior": "normal", "mu": 0.03, "sigma": 0.002, "lower": 0.022, "upper": 0.04, "unit": "m"},
        "w_bottom": {"prior": "normal", "mu": 0.6, "sigma": 0.01, "lower": 0.56, "upper": 0.64, "unit": ""}},
        "times": [86400.0]}
    return raw


def occluders(truth_px: np.ndarray) -> dict:
    """Polygons (px) of the ruler, the reflection band and the label, placed relative to the true
    falling leg (the ruler across it mid-way) so the scene keeps its features if the render moves."""
    main = truth_px[np.all(np.isfinite(truth_px), axis=1)]
    low = int(np.argmax(main[:, 1]))  # the bounce: the lowest point of the falling leg
    fall = main[:low]
    k = int(0.55 * len(fall))
    p = fall[k]
    t = fall[min(k + 5, len(fall) - 1)] - fall[max(k - 5, 0)]
    t = t / np.hypot(*t)
    n = np.array([-t[1], t[0]])

    def quad(c, a, b, ha, hb):
        return np.array([c - ha * a - hb * b, c + ha * a - hb * b, c + ha * a + hb * b, c - ha * a + hb * b])

    # the ruler: 10 px wide (4 mm) across the beam, long, tilted off its normal by 15 degrees
    ang = math.radians(15.0)
    ax = n * math.cos(ang) + t * math.sin(ang)
    ruler = quad(p, ax, np.array([-ax[1], ax[0]]), 120.0 * Z, 5.0 * Z)
    rise = main[low + 1:]
    q = rise[int(0.5 * len(rise))] if len(rise) > 10 else main[-1]
    band_dir = np.array([math.cos(math.radians(60.0)), math.sin(math.radians(60.0))])
    band = quad(q, band_dir, np.array([-band_dir[1], band_dir[0]]), 400.0 * Z, 9.0 * Z)
    # the label: 70 x 34 px, 25 px beside the beam (above the falling leg's first third)
    c = fall[int(0.3 * len(fall))] - 45.0 * Z * n * np.sign(n[1] if n[1] != 0 else 1.0)
    label = quad(c, np.array([1.0, 0.0]), np.array([0.0, 1.0]), 35.0 * Z, 17.0 * Z)
    return {"ruler": ruler, "reflection_band": band, "label": label}


def composite(rgb: np.ndarray, occ: dict, laser: np.ndarray) -> np.ndarray:
    """Paint the occluders into the linear radiance (a 4x supersampled mask, so edges are smooth).

    The render is the beam's radiance times the laser colour ``laser`` plus a grey background;
    the two are separated per pixel (least squares) and the background is rescaled so its white
    squares are 35 % of the beam's peak (a dim lab behind a bright beam), then the occluders are
    set in those units.
    """
    A = np.column_stack([laser, np.ones(3)])
    coef = np.linalg.lstsq(A, rgb.reshape(-1, 3).T, rcond=None)[0]
    beam = np.maximum(coef[0], 0.0).reshape(H, W)
    bg = np.maximum(coef[1], 0.0).reshape(H, W)
    beam_peak = float(np.percentile(beam, 99.99))
    bg *= 0.35 * beam_peak / max(float(np.percentile(bg, 99.0)), 1e-30)
    out = (beam[..., None] * laser + bg[..., None]).astype(np.float32)
    ss = 4

    def mask(poly, blur=0.0):
        m = np.zeros((H * ss, W * ss), np.float32)
        cv2.fillPoly(m, [np.round((poly + 0.5) * ss - 0.5).astype(np.int32)], 1.0)
        m = cv2.resize(m, (W, H), interpolation=cv2.INTER_AREA)
        return cv2.GaussianBlur(m, (0, 0), blur) if blur > 0 else m

    # reflection band: additive white light, 60 % of the beam's peak, soft edges
    mb = mask(occ["reflection_band"], 3.0 * Z)
    out += (0.6 * beam_peak * mb)[..., None] * np.array([1.0, 1.0, 0.97], np.float32)
    # ruler: brushed steel (grey, a gentle gradient along it) with dark ticks every 2.5 px-ish
    mr = mask(occ["ruler"])
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    a = occ["ruler"][1] - occ["ruler"][0]
    a = a / np.hypot(*a)
    u = (xx - occ["ruler"][0][0]) * a[0] + (yy - occ["ruler"][0][1]) * a[1]
    steel = 0.25 * beam_peak * (1.0 + 0.2 * np.sin(u / (37.0 * Z)))
    ticks = (np.mod(u, 6.25 * Z) < 1.2 * Z).astype(np.float32)
    v = (xx - occ["ruler"][0][0]) * -a[1] + (yy - occ["ruler"][0][1]) * a[0]
    ticks *= (v < Z * (3.5 + 2.0 * (np.mod(u, 25.0 * Z) < 1.2 * Z)))  # longer ticks every 1 cm
    lum = steel * (1.0 - 0.8 * ticks)
    out = out * (1.0 - mr[..., None]) + (mr * lum)[..., None]
    # label: white paper with black print
    ml = mask(occ["label"])
    paper = np.full((H, W), 0.5 * beam_peak, np.float32)
    txt = np.zeros((H, W), np.uint8)
    x0, y0 = occ["label"][0]
    for k, line in enumerate(("60% sucrose", "12.03. 09h")):
        cv2.putText(txt, line, (int(x0) + 3 * Z, int(y0) + (14 + 13 * k) * Z), cv2.FONT_HERSHEY_SIMPLEX, 0.3 * Z, 255,
                    Z, cv2.LINE_AA)
    paper *= 1.0 - 0.9 * txt.astype(np.float32) / 255.0
    out = out * (1.0 - ml[..., None]) + (ml * paper)[..., None]
    return out.astype(np.float32)


def hidden(px: np.ndarray, polys: list[np.ndarray], grow: float) -> np.ndarray:
    """Truth points within ``grow`` px of an opaque occluder."""
    out = np.zeros(len(px), bool)
    for poly in polys:
        c = poly.astype(np.float32).reshape(-1, 1, 2)
        d = np.array([cv2.pointPolygonTest(c, (float(x), float(y)), True) for x, y in px])
        out |= d > -grow
    return out


def _render_part(cfg: dict) -> dict:
    """What the render depends on (the fit section does not change it)."""
    return {k: v for k, v in cfg.items() if k != "fit"}


def main() -> int:
    raw = scene_config()
    cfg_path = HERE / f"scene{SUFFIX}.yaml"
    cfg_path.write_text("# Made by make_real_scene.py; do not edit by hand.\n" + yaml.safe_dump(raw, sort_keys=False))
    cfg = config.load(cfg_path)
    # an existing render of the same config may be reused (python make_real_scene.py RENDER.exr)
    keep = Path(sys.argv[1]) if len(sys.argv) > 1 and sys.argv[1] != "--scale" else None
    with tempfile.TemporaryDirectory() as td:
        exr = keep or Path(td) / "scene.exr"
        if not exr.is_file() or _render_part(json.loads(read_exr(exr)[1]["config"])) != _render_part(cfg):
            rc = cli.main(["simulate", str(cfg_path), "-o", str(exr)])
            if rc:
                return rc
        chans, attrs = read_exr(exr)
        truth = render_truth(exr, cfg)
    rgb = np.stack([chans["R"], chans["G"], chans["B"]], -1).astype(np.float32)
    from pipeline.imageio import header_json
    t = header_json(attrs, "truth")
    px = np.asarray(t["beam_px"], float).reshape(-1, 2)
    occ = occluders(px[np.asarray(t["visible"], bool)])
    from pipeline.render.render import laser_rgb
    photo.write_photo(HERE / f"photo{SUFFIX}.jpg", composite(rgb, occ, laser_rgb(cfg["laser"]["wavelength"])), cfg)
    sigma = 2.0 * Z  # the beam's sigma at this scale
    visible = []
    from pipeline.measure.centerline.bench import _split_visible
    for pc in truth["pieces"]:
        vis = ~hidden(pc, [occ["ruler"], occ["label"]], 3.0 * sigma)
        visible += _split_visible(pc, vis)
    out = {"pieces": truth["pieces"], "visible": visible, "others": truth["others"], "occluders": occ}
    # 1e-3 px is far below what is compared (and keeps the file small)
    out = {k: [np.round(p, 3).tolist() for p in v] if isinstance(v, list) else
           {n: np.round(p, 3).tolist() for n, p in v.items()} for k, v in out.items()}
    (HERE / f"truth{SUFFIX}.json").write_text(json.dumps(out))
    print(f"{HERE}: photo{SUFFIX}.jpg, truth{SUFFIX}.json ({len(visible)} visible pieces, {len(truth['others'])} other branches)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

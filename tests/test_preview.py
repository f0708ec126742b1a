"""The scene preview (pipeline.render.preview, ``rrte simulate --preview``): the tank's edges are
drawn where the camera sees them, and the image is cropped to the tank.

The expected pixels come from closed forms, not from the tracer the preview uses: a point on the
outer front face is seen straight through air (the pinhole projection); a point seen through flat
layers along y (the front glass, then water or the headspace's air) lies where the ray that
keeps n sin(theta) across the layers reaches it (Snell), found by a 1-D root. The layers must be
homogeneous for that: the default scene's liquid is water to within 1e-5 in n above z = 0.065 m
(asserted), so the back edges are checked there and in the headspace.
"""

from __future__ import annotations

import math

import numpy as np
import yaml
from PIL import Image
from scipy.optimize import brentq

from pipeline import cli, config, imageio
from pipeline.optics import camera as cammod
from pipeline.physics import medium as md
from pipeline.render import preview

#: the default scene at half size (same field of view); few sub-rays: the beam is not under test
SMALL = {"width": 640, "height": 400, "fx": 750.0}


def seen_through_layers(cam: cammod.Camera, X: np.ndarray, layers: list[tuple[float, float]]) -> np.ndarray:
    """Pixel of world point X seen from the camera (in air, on the -y side) through flat layers
    ``(thickness along y, index)`` that end at X's y: solve sum_i d_i tan(theta_i) = the transverse
    distance, with sin(theta_i) = sin(theta_air) / n_i, then project the point where the ray enters
    the first layer (from there to the camera the ray is straight)."""
    C = cam.center
    air = X[1] - sum(d for d, _ in layers) - C[1]
    rho_vec = np.array([X[0] - C[0], X[2] - C[2]])
    rho = float(np.hypot(*rho_vec))

    def reach(s):   # transverse distance covered for sin(theta_air) = s
        return air * s / math.sqrt(1 - s * s) + sum(d * (s / n) / math.sqrt(1 - (s / n) ** 2) for d, n in layers)

    s = brentq(lambda s: reach(s) - rho, 0.0, 0.999999, xtol=1e-15)
    r_air = air * s / math.sqrt(1 - s * s)
    e = rho_vec / rho
    P = np.array([C[0] + e[0] * r_air, C[1] + air, C[2] + e[1] * r_air])
    return cam.project(P[None])[0]


def line_peak(img: np.ndarray, px: np.ndarray, along_x: bool, window: int = 2, wide: int = 8) -> tuple[int, float]:
    """Offset (px) of the brightest pixel within ``window`` of ``px`` across a line (a row if the
    line is vertical, a column if horizontal), and its contrast (8-bit levels) over the median of
    ``wide`` px either side."""
    u, v = np.round(px).astype(int)
    grey = img.astype(float).mean(axis=-1)
    prof = grey[v, u - wide:u + wide + 1] if along_x else grey[v - wide:v + wide + 1, u]
    mid = prof[wide - window:wide + window + 1]
    return int(np.argmax(mid)) - window, float(mid.max() - np.median(prof))


def test_preview_draws_the_tank_where_the_camera_sees_it(tmp_path):
    raw = config.read_yaml(config.DEFAULT_CONFIG)[0]
    raw["camera"] = SMALL
    raw["render"] = {"sub_rays": 4}
    f = tmp_path / "small.yaml"
    f.write_text(yaml.safe_dump(raw))
    png, exr = tmp_path / "preview.png", tmp_path / "render.exr"
    assert cli.main(["simulate", str(f), "-o", str(exr), "--preview", str(png), "--quiet"]) == 0
    cfg = config.load(f)
    cam = cammod.camera_from_config(cfg["camera"])
    img = np.asarray(Image.open(png).convert("RGB"))  # 8-bit sRGB, as a viewer shows it
    x0, y0, x1, y1 = preview.read_crop(png)
    assert img.shape[:2] == (y1 - y0, x1 - x0)
    beam_dist = imageio.read_exr(exr)[0]["truth.dist_px"]

    t = cfg["tank"]
    L, W, Ht, Hl = t["inner_length"], t["inner_width"], t["inner_height"], t["liquid_height"]
    tw, tb, ng = t["wall_thickness"], t["bottom_thickness"], t["glass_index"]
    liquid = md.liquid_from_config(cfg)
    n_water = math.sqrt(md.n2_half_grad(liquid.kind, liquid.params, liquid.table, 0.0, 0.0, Hl)[0])
    for z in (0.065, 0.07):  # 1e-5 in n moves a point seen through W of it by < 1e-6 m (0.001 px)
        n = math.sqrt(md.n2_half_grad(liquid.kind, liquid.params, liquid.table, 0.0, 0.0, z)[0])
        assert abs(n - n_water) < 1e-5
    glass = [(tw, ng)]
    # (point, layers it is seen through, the edge runs vertically in the image)
    checks = []
    for x in (-tw, L + tw):                                   # outer front vertical edges
        checks += [((x, -tw, z), [], True) for z in (0.07, 0.12)]
    for x in (0.0, L):                                        # inner front, inner back vertical edges
        checks += [((x, 0.0, z), glass, True) for z in (0.07, 0.12)]
        checks += [((x, W, 0.07), glass + [(W, n_water)], True), ((x, W, 0.12), glass + [(W, 1.0)], True)]
    for x in (0.1, 0.2, 0.3):                                 # horizontal edges along x
        checks += [((x, -tw, Ht), [], False), ((x, -tw, -tb), [], False),      # outer front top, bottom
                   ((x, 0.0, Hl), glass, False), ((x, 0.0, 0.0), glass, False)]  # surface, inner bottom
    seen = []
    for X, layers, vertical in checks:
        px = seen_through_layers(cam, np.array(X, float), layers) if layers else cam.project(np.array([X]))[0]
        seen.append(px)
        u, v = np.round(px).astype(int)
        if beam_dist[v, u] < 12:  # the beam outshines the edge here
            continue
        off, contrast = line_peak(img, px - [x0, y0], along_x=vertical)
        assert abs(off) <= 1 and contrast > 20, (X, px, off, contrast)
    # cropped to the tank: its outline is the outer front face (the nearest), plus a margin of
    # preview.CROP_MARGIN of its width
    seen = np.array(seen)
    (left, bottom), (right, top) = cam.project(np.array([[-tw, -tw, -tb], [L + tw, -tw, Ht]]))
    m = preview.CROP_MARGIN * (right - left) + 2
    assert left - m <= x0 <= left and right < x1 <= right + m and top - m <= y0 <= top and bottom < y1 <= bottom + m
    assert seen[:, 0].min() >= x0 and seen[:, 0].max() < x1 and x1 - x0 < cam.width

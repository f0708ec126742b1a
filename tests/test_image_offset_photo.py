"""The image-offset prediction reproduces what the extractor does with a clipped photo (issue 17).

The render of test_extract_render's session fixture (configs/bouncing_330.yaml at 800 x 500 px) is
exposed as the photo pipeline exposes it, clipped (``photo.saturation`` 4: a wide clipped core)
but without noise, and extracted by ``rrte extract``'s code. At the render's own parameters the prediction
(:func:`pipeline.infer.photo_offset.extracted_centres`: the band of pixels rendered, exposed,
clipped, fitted by the extractor's profile fit) must put the centre where the extractor put it,
along the stretches of the beam whose windows held clipped pixels; the clean, unclipped radiance's
centre (the old prediction) misses it there. Stretch medians, not single points: the correction's
use is the beam's mean offset over tens of px (a single point's window sits up to ~0.05 px
differently on the pixel grid than the extractor's second pass put it).
"""

from __future__ import annotations

import copy

import cv2
import numpy as np


def test_prediction_follows_the_extractor_on_a_clipped_photo(bouncing_render_case, tmp_path):
    from pipeline import config
    from pipeline.imageio import read_image
    from pipeline.infer.image_offset import centerline_geometry
    from pipeline.infer.photo_offset import extracted_centres
    from pipeline.measure.centerline import extract_file
    from pipeline.measure.centerline.result import FLAG_NEAR_BRANCH, FLAG_SATURATED
    from pipeline.optics.camera import camera_from_config
    from pipeline.render.photo import sensor

    case = bouncing_render_case
    cfg = config.load(case["config"])
    rgb, _ = read_image(case["exr"])
    p = copy.deepcopy(cfg["photo"])
    p["saturation"] = 4.0
    gain = p["saturation"] * p["full_well"] / np.percentile(rgb.max(axis=-1), 99.99)  # as photo_like exposes
    img8 = sensor(rgb.astype(float) * gain + p["ambient"] * p["full_well"], p, None)
    png = tmp_path / "clipped.png"
    cv2.imwrite(str(png), img8[..., ::-1])
    csv = tmp_path / "clipped.csv"
    extract_file(png, cfg, csv)
    geom = centerline_geometry(csv)
    fl = geom["flags"].astype(np.int64)
    # the clipped points; not those the extractor split with a rejected ridge (no prediction there)
    sat = ((fl & FLAG_SATURATED) != 0) & ((fl & FLAG_NEAR_BRANCH) == 0)
    assert sat.sum() >= 30, sat.sum()  # the clipped core is what this test is about
    cfg_m = dict(cfg, photo=p)
    got = extracted_centres(cfg_m, cfg, camera_from_config(cfg["camera"]), geom, csv, noise=False)
    assert got["kind"] == "srgb8"
    mu, clean = got["mu"][sat], got["mu_clean"][sat]
    ok = np.isfinite(mu) & np.isfinite(clean)
    assert ok.mean() > 0.9
    idx = np.nonzero(ok)[0]
    stretches = [idx[i:i + 15] for i in range(0, len(idx) - 14, 15)]
    assert len(stretches) >= 8
    # per stretch of 15 clipped points, the median offset of the model's extracted centre from the
    # extractor's (new) and of the clean radiance's centre from it (old); measured 2026-12-22:
    # median over the 12 stretches 0.007 px (new) and 0.074 px (old)
    new = float(np.median([abs(np.median(mu[j])) for j in stretches]))
    old = float(np.median([abs(np.median(clean[j])) for j in stretches]))
    assert new < 0.03, (new, old)
    assert old > 0.06 and old > 3.0 * new, (new, old)

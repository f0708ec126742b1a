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
import pytest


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


@pytest.mark.slow
def test_the_model_takes_the_photos_background_level_not_the_configs(tmp_path):
    """No config describes the brightness of the scene behind the tank: a photo whose background is
    0.25 x the config's (tests/data/real_scene's config without its markers, rendered, its background
    scaled before the photo pipeline) must be modelled with the photo's background level, as a
    model whose config holds that level exactly would model it."""
    import yaml

    from pipeline import cli, config
    from pipeline.imageio import read_exr
    from pipeline.infer.forward import ForwardModel
    from pipeline.infer.image_offset import centerline_geometry, model_render_config
    from pipeline.infer.photo_offset import extracted_centres
    from pipeline.measure.centerline import extract_file
    from pipeline.measure.centerline.bench import REAL_SCENE
    from pipeline.render import photo
    from pipeline.render.render import laser_rgb

    k = 0.25
    raw = yaml.safe_load((REAL_SCENE / "scene.yaml").read_text())
    raw.pop("markers")
    (tmp_path / "scene.yaml").write_text(yaml.safe_dump(raw))
    cfg = config.load(tmp_path / "scene.yaml")
    assert cli.main(["simulate", str(tmp_path / "scene.yaml"), "-o", str(tmp_path / "scene.exr")]) == 0
    ch, _ = read_exr(tmp_path / "scene.exr")
    rgb = np.stack([ch["R"], ch["G"], ch["B"]], -1).astype(float)
    laser = np.asarray(laser_rgb(cfg["laser"]["wavelength"]), float)
    # the render is the beam's radiance times the laser colour plus a grey background: separated
    coef = np.linalg.lstsq(np.column_stack([laser, np.ones(3)]), rgb.reshape(-1, 3).T, rcond=None)[0]
    beam, bg = (c.reshape(rgb.shape[:2]) for c in coef)
    photo.write_photo(tmp_path / "photo.jpg", beam[..., None] * laser + k * bg[..., None], cfg)
    csv = tmp_path / "photo.csv"
    extract_file(tmp_path / "photo.jpg", cfg, csv, config_source=str(tmp_path / "scene.yaml"))
    geom = centerline_geometry(csv)
    theta = {n: float(cfg["medium"][n]) for n in ("D", "sigma0", "h0", "w_bottom")}
    cfg_k, cam_k = model_render_config(cfg, theta, 0, ForwardModel(cfg, coordinates="seen"), sub_rays=96)
    got = extracted_centres(cfg, cfg_k, cam_k, geom, csv)
    # the model whose config's background is the photo's
    cfg_kk = copy.deepcopy(cfg_k)
    for key in ("white", "black", "wall"):
        cfg_kk["render"]["background"][key] = k * float(cfg_kk["render"]["background"][key])
    exact = extracted_centres(cfg, cfg_kk, cam_k, geom, csv, background="config")
    at_config = extracted_centres(cfg, cfg_k, cam_k, geom, csv, background="config")
    assert got["background"]["source"] == "photo" and got["background"]["points"] > 0.9 * len(geom["seen"])
    # measured 2026-12-22 (96 sub-rays): 0.2515 (the points' quartiles 0.2499-0.2530)
    assert abs(got["background"]["scale"] / k - 1.0) < 0.03, got["background"]
    ok = np.isfinite(got["mu"]) & np.isfinite(exact["mu"])
    assert ok.sum() > 0.9 * np.isfinite(exact["mu"]).sum()
    # measured: 0.012 px RMS from the exact model over 598 points (one global scale: 0.015); the
    # model at the config's level (4 x the photo's) 0.40 px from it and from the extraction
    rms = float(np.sqrt(np.mean((got["mu"][ok] - exact["mu"][ok]) ** 2)))
    both = np.isfinite(at_config["mu"]) & np.isfinite(exact["mu"])
    rms_config = float(np.sqrt(np.mean((at_config["mu"][both] - exact["mu"][both]) ** 2)))
    assert rms < 0.03, (rms, rms_config)
    assert rms_config > 0.2, (rms, rms_config)
    # without the photo: the config's level, said so
    (tmp_path / "photo.jpg").rename(tmp_path / "elsewhere.jpg")
    with pytest.warns(UserWarning, match="config's background level"):
        lost = extracted_centres(cfg, cfg_k, cam_k, geom, csv)
    assert lost["background"]["source"] == "config" and "not found" in lost["background"]["note"]
    np.testing.assert_array_equal(lost["mu"], at_config["mu"])

"""Beam centerline extraction against analytic truth (issue 4 acceptance figures).

The synthetic beam's cross-section is an exact pixel-integrated Gaussian centred on the analytic
curve (see pipeline.workflow.synthetic_beam), so the RMS perpendicular distance measures the extractor.
Thresholds are the issue's acceptance figures, not fitted to the results.
"""

import hashlib
import json

import numpy as np
import pytest
from synth_images import (
    BeamScene,
    compare_to_truth,
    distance_to_polyline,
    photo_jpeg,
    photo_scene,
    render_clean,
    render_photo_linear,
    sensor,
    visible_truth,
)

from pipeline.errors import InputError, NoBeamError
from pipeline.imageio import read_image
from pipeline.measure import centerline as C
from pipeline.optics.camera import look_at

SEEDS = (3, 11, 13)


@pytest.fixture(scope="module")
def clean():
    img, truth = render_clean(BeamScene())
    cl = C.extract(img, {"encoding": "linear", "saturation": float("inf")}, {})
    return cl, truth


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    d = tmp_path_factory.mktemp("photos")
    out = []
    for seed in SEEDS:
        jpg, truth = photo_jpeg(photo_scene(), seed=seed)
        p = d / f"photo_{seed}.jpg"
        p.write_bytes(jpg)
        img, meta = read_image(p)
        out.append((p, C.extract(img, meta, {}), truth))
    return out


def test_clean_accuracy(clean):
    cl, truth = clean
    r = compare_to_truth(cl.xy(), truth)
    assert r["rms_px"] < 0.1
    assert r["completeness"] >= 0.98
    assert r["max_false_segment_px"] <= 5.0


def test_photo_rms(photos):
    for _, cl, truth in photos:
        assert compare_to_truth(cl.xy(), truth)["rms_px"] < 0.3


@pytest.fixture(scope="module")
def photo_visible():
    return visible_truth(photo_scene())


def test_photo_visible_length(photo_visible):
    """Only the entry spot's clipped core hides the beam: the first ~6 px of the truth.

    The spot (sigma 5 px, 6x full scale) clips the laser channel over the whole beam profile out
    to ~6 px from the entry; everywhere else, the bounce tips included, the beam's unclipped
    flanks pin its position far below the 1 px match distance (Cramer-Rao bound <= 0.11 px).
    """
    truth = photo_scene().truth()
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(truth, axis=0).T))])
    hidden = s[~photo_visible]
    assert 4.0 <= hidden.max() <= 8.0 and hidden.min() == 0.0
    assert photo_visible[s > 8.0].all()


def test_photo_completeness(photos, photo_visible):
    # measurements only: the saturated bounce tips' predicted points are not counted (not data)
    for _, cl, truth in photos:
        assert compare_to_truth(cl.xy(), truth, visible=photo_visible)["completeness"] >= 0.98


def test_photo_losses_only_at_bounce_tips(photos, photo_visible):
    """Every visible stretch the measurements miss lies at a saturated bounce tip.

    There the two branches come closer than 2.5 fitted widths (~6 px, FLAG_OVERLAP) within ~6 px
    of the tip along each branch, and the bounce glow spoils the flank fits ~4 px farther out: the
    gaps measured are 8-10 px either side of the tip; 12 px leaves a pixel or two for the noise.
    Just past the entry spot's hidden core the first 1-2 visible pixels hold the beam only in a
    few dim flank pixels (Cramer-Rao bound 0.1-0.9 px): up to 2.5 px are allowed there.  A gap
    anywhere else (a ghost's bounce tip crossing the beam, the far end) fails this test.
    """
    truth = photo_scene().truth()
    L = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(truth, axis=0).T))])
    tips = distance_to_polyline(BeamScene(amplitude=3.0).bounce_points(), truth)[1]
    nb = int(np.ceil(L[-1]))
    vis = np.zeros(nb, bool)
    vis[np.clip(L[photo_visible].astype(int), 0, nb - 1)] = True
    for _, cl, _ in photos:
        d, s = distance_to_polyline(cl.xy(), truth)
        cov = np.zeros(nb, bool)
        for off in (-0.5, 0.0, 0.5):  # as compare_to_truth counts a bin
            cov[np.clip((s[d <= 1.0] + off).astype(int), 0, nb - 1)] = True
        missed = np.nonzero(vis & ~cov)[0] + 0.5
        at_tip = np.min(np.abs(missed[:, None] - tips[None, :]), axis=1) <= 12.0
        at_entry = missed <= L[~photo_visible].max() + 2.5
        assert np.all(at_tip | at_entry), missed[~(at_tip | at_entry)]


def test_photo_far_end_measured(photos):
    """The beam's end is measured: the last point lies within the match distance of the true end
    and no farther back than one sampling step (the ridge detector alone stopped 2-8 px short)."""
    for _, cl, truth in photos:
        L = float(np.sum(np.hypot(*np.diff(truth, axis=0).T)))
        d, s = distance_to_polyline(cl.xy()[-1:], truth)
        assert d[0] <= 1.0 and s[0] >= L - 1.0


def test_entry_spot_measured(photos):
    """The beam is measured into the saturated entry spot's halo, up to its clipped core.

    The spot's glow (sigma 5 px, 6x full scale in the laser channel) clips the laser channel out to
    about 7 px from the entry; the glow is subtracted and the flanks fitted from there on, so the
    first measurement lies within 10 px of the true start (it was 14-15 px when the whole halo
    was masked).  Those points must still match the truth (1 px, the completeness criterion) and
    their standard errors must cover their errors (|z| < 4: a few points, no rare tail expected).
    """
    for _, cl, truth in photos:
        m = cl.valid
        d, s = distance_to_polyline(cl.xy(), truth)
        assert s.min() <= 10.0
        near = s < 14.0
        assert near.sum() >= 3 and d[near].max() <= 1.0
        z = C.bench._signed_residuals(cl, truth)
        assert np.all(np.abs(z[near]) < 4.0)
        assert np.all(cl.flags[m][near] & C.FLAG_SATURATED)  # flank fits: the core is clipped


def test_photo_no_long_false_segment(photos):
    for _, cl, truth in photos:
        assert compare_to_truth(cl.xy(), truth)["max_false_segment_px"] <= 5.0


def test_photo_standard_errors_are_honest(photos):
    z = np.concatenate([C.bench._signed_residuals(cl, truth) for _, cl, truth in photos])
    assert 0.8 <= np.std(z) <= 1.25


def test_order_flags_and_masks(photos):
    _, cl, truth = photos[0]
    # beam order from the entry (left): the first point is near the true start, the last near the end
    assert np.hypot(*(cl.xy()[0] - truth[0])) < 30 and np.hypot(*(cl.xy()[-1] - truth[-1])) < 10
    assert np.all(np.diff(cl.s) >= 0)
    assert sum(name.startswith("aruco") for name, _ in cl.masks) == 4
    assert (cl.flags & C.FLAG_SATURATED).sum() > 0.5 * len(cl.flags)  # the photo's core is clipped
    reasons = {c.reason for c in cl.candidates}
    assert any(r.startswith("straight") for r in reasons) and any(r.startswith("ghost") for r in reasons)


def test_entry_side_reverses(clean):
    img, truth = render_clean(BeamScene())
    cl = C.extract(img, {"encoding": "linear", "saturation": float("inf")}, {"entry_side": "right"})
    assert np.hypot(*(cl.xy()[0] - truth[-1])) < 10


def test_extract_file_outputs(photos, tmp_path):
    p, _, truth = photos[0]
    cam = look_at([0.2, -0.6, 0.04], [0.2, 0.05, 0.04], fx=2000, width=1600, height=1000, dist=[-0.1, 0, 0, 0, 0])
    cfg = {"extract": {}, "camera": {"width": 1600, "height": 1000, "fx": 2000.0, "dist": [-0.1, 0, 0, 0, 0]}}
    out = tmp_path / "c.csv"
    cl = C.extract_file(p, cfg, out, overlay=tmp_path / "o.png")
    cols = C.read_centerline_csv(out)
    assert list(cols) == list(C.Centerline.COLUMNS)
    np.testing.assert_allclose(cols["x_px"], cl.x, atol=1e-5)
    und = cam.undistort_pixels(np.column_stack([cl.x, cl.y]))
    np.testing.assert_allclose(np.column_stack([cols["x_undist_px"], cols["y_undist_px"]]), und, atol=1e-5)
    side = json.loads((tmp_path / "c.json").read_text())
    assert side["input_sha256"] == hashlib.sha256(p.read_bytes()).hexdigest()
    assert side["software"]["version"] == __import__("pipeline").__version__
    assert side["config"]["extract"]["color"] == "green"
    assert (tmp_path / "o.png").stat().st_size > 1000


def _green_blob_only():
    sc = BeamScene(beam=False)
    lin = render_photo_linear(sc, distractors=False)
    yy, xx = np.mgrid[0:sc.height, 0:sc.width]
    lin += (0.8 * np.exp(-((xx - 600) ** 2 + (yy - 700) ** 2) / (2 * 9.0 ** 2)))[..., None] * np.array([0.2, 1.0, 0.3])
    return sensor(lin, np.random.default_rng(0))


def test_no_beam_writes_overlay_and_raises(tmp_path):
    p = tmp_path / "nobeam.jpg"
    p.write_bytes(_green_blob_only())
    with pytest.raises(NoBeamError, match="no laser beam found"):
        C.extract_file(p, {"extract": {}}, tmp_path / "c.csv", overlay=tmp_path / "o.png")
    assert (tmp_path / "o.png").exists() and not (tmp_path / "c.csv").exists() and not (tmp_path / "c.json").exists()


def test_no_beam_with_all_distractors():
    jpg, _ = photo_jpeg(BeamScene(amplitude=3.0, beam=False), seed=3)
    with pytest.raises(NoBeamError):
        C.extract(C.bench._decode_jpeg_bytes(jpg), {"encoding": "srgb", "saturation": 1.0}, {})


def test_colour_that_matches_nothing(photos, tmp_path):
    p = photos[0][0]
    # no beam in the selected colour: exit 3, and the colour is suggested (the beam is green)
    with pytest.raises(NoBeamError, match="no laser beam found.*another colour: set extract.color"):
        C.extract_file(p, {"extract": {"color": "red"}}, tmp_path / "c.csv", overlay=tmp_path / "o.png")
    assert [f.name for f in tmp_path.iterdir()] == ["o.png"]  # the overlay shows what was looked at
    grey = read_image(p)[0].mean(axis=2)
    with pytest.raises(InputError, match="greyscale"):
        C.extract(grey, {}, {"color": "green"})


def test_bad_inputs(tmp_path):
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"\xff\xd8\xff garbage")
    with pytest.raises(InputError, match="cannot decode"):
        C.extract_file(bad, {"extract": {}}, tmp_path / "c.csv")
    with pytest.raises(InputError, match="unknown key"):
        C.extract_config({"colour": "green"})
    with pytest.raises(InputError, match="must be one of"):
        C.extract_config({"color": "purple"})
    assert sorted(x.name for x in tmp_path.iterdir()) == ["bad.jpg"]


def test_bench_extract_keys_small(bouncing_render_case):
    # the render part from the render tests' own case (tests/conftest.py), not a second render;
    # the split scene is tested in tests/test_real_scene.py
    r = C.bench_extract(include_24mp=False, include_split=False, render_case=bouncing_render_case)
    for k in ("rms_px_clean", "rms_px_photo", "completeness", "max_false_segment_px", "seconds_1600x1000",
              "rms_px_render_photo", "completeness_render", "completeness_real_scene"):
        assert np.isfinite(r[k])
    assert r["rms_px_render_photo"] == bouncing_render_case["photo"]["rms_px"]


def test_predicted_points_across_bounces(photos):
    """The saturated bounce tips are bridged by predictions from both sides, flagged as such, and
    their standard errors describe their real error (same bounds as the measured points)."""
    z_all = []
    for _, cl, truth in photos:
        pred = cl.predicted
        assert pred.any() and not np.any(cl.valid[pred])  # flagged, and not counted as measurements
        assert np.all(np.isnan(cl.width[pred]))  # nothing was measured there
        xy = np.column_stack([cl.x[pred], cl.y[pred]])
        d, _ = distance_to_polyline(xy, truth)
        assert d.max() <= 1.0  # the completeness criterion's match distance
        # every bounce tip (the true corner) has a predicted point within 1 px
        for b in BeamScene(amplitude=3.0).bounce_points():
            assert np.hypot(*(xy - b).T).min() <= 1.0
        z_all.append(C.bench._signed_residuals(cl, truth, pred))
    z = np.concatenate(z_all)
    # ~80 strongly correlated points (one side fit each): a loose check that the errors are not
    # understated by much more than the sampling spread of such a small set
    assert np.std(z) <= 2.0


def test_bottom_glass_jump_bound_uses_the_configs_index_table():
    """The longest jump through the bottom glass (a beam at grazing incidence: sin theta_g =
    n_liquid / n_glass) is bounded with the largest index of the config's medium.index_table, not
    sucrose's 1.46: a denser solute's beam re-enters the liquid farther on."""
    import math

    from pipeline.measure.centerline.path import _N_LIQUID_MAX, _max_bottom_jump, predict_beam_geometry
    tank = {"bottom_thickness": 0.005, "glass_index": 1.5168}
    sucrose = _max_bottom_jump(tank, {"model": "series"})
    assert sucrose == _max_bottom_jump(tank)
    s = _N_LIQUID_MAX / 1.5168
    assert sucrose == pytest.approx(0.01 * s / math.sqrt(1 - s * s))
    table = {"points": [[0.0, 1.333], [0.3, 1.40], [0.6, 1.49]], "source": "test: a dense solute",
             "temperature_C": 20, "wavelength_nm": 589}
    dense = _max_bottom_jump(tank, {"model": "series", "index_table": table})
    s = 1.49 / 1.5168
    assert dense == pytest.approx(0.01 * s / math.sqrt(1 - s * s))
    assert dense > 1.4 * sucrose  # 52 mm instead of 36 mm
    # and the image-space bound that extract_file hands the linking
    from pipeline import config as config_mod
    cfg = config_mod.load(config_mod.DEFAULT_CONFIG)
    assert predict_beam_geometry(cfg)["bottom_jump_px"] == pytest.approx(
        predict_beam_geometry(cfg)["px_per_m"] * sucrose, rel=1e-12)
    cfg["medium"] = {**cfg["medium"], "index_table": table}
    geo = predict_beam_geometry(cfg)  # (its pixel scale moves a little too: the camera looks through the liquid)
    assert geo["bottom_jump_px"] == pytest.approx(geo["px_per_m"] * dense, rel=1e-12)

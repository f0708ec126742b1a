"""Centerline extraction on the project's own physically based renders (issue 4 acceptance).

A reduced version of configs/bouncing_330.yaml (800 x 500 px at the shipped fx = 1500, so the
beam has its usual width in pixels; 48 laser sub-rays) is rendered once with ``rrte simulate``
into a temporary folder; the clean EXR and the photo-like JPEG (Bayer, shot/read noise, saturated
core, JPEG 70) are extracted through ``extract_file`` with the scene config and no extract
settings (the defaults must work), and compared to the render's ground truth: the main branch's
projected centerline in the EXR header, and the other Fresnel branches traced and projected the
same way (pipeline.measure.centerline.render_truth).

Thresholds are the issue's acceptance figures, not fitted to the results.  The comparison's own
error is negligible against them: the truth is sampled every ~1 px on curves of radius >~ 300 px,
so measuring the distance to its chords errs by < 1 / (8 * 300) px.
"""

from pathlib import Path

import numpy as np
import pytest

from pipeline.measure import centerline as C

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "bouncing_330.yaml"


@pytest.fixture(scope="module")
def case(bouncing_render_case):
    return bouncing_render_case  # tests/conftest.py: rendered once, shared with test_centerline's bench test


@pytest.mark.parametrize("kind, rms_max", [("clean", 0.1), ("photo", 0.3)])
def test_accuracy_completeness_no_false_segment(case, kind, rms_max):
    r = case[kind]
    assert r["rms_px"] < rms_max
    # the true length left after leaving out the stretches near other branches (2 beam widths)
    # must be a real part of the beam, or completeness would mean little
    assert r["true_length_px"] > 300
    assert r["completeness"] >= 0.98
    assert r["max_false_segment_px"] <= 5.0
    assert r["outside_image"] == 0


def test_photo_standard_errors_are_honest(case):
    assert 0.8 <= case["photo"]["normalised_residual_std"] <= 1.25


@pytest.mark.parametrize("kind", ["clean", "photo"])
def test_one_ordered_curve_through_the_bounce(case, kind):
    cl = case[kind + "_centerline"]
    pieces = case["truth"]["pieces"]
    assert len(pieces) == 2  # enters at the left border, down to the bottom, up from the glass
    xy = cl.xy()
    # beam order: starts where the true beam enters the image, ends where it leaves it
    assert np.hypot(*(xy[0] - pieces[0][0])) < 5.0
    assert np.hypot(*(xy[-1] - pieces[-1][-1])) < 5.0
    assert np.all(np.diff(cl.s) >= 0)
    # every valid point before the jump lies on the down-leg, every one after on the up-leg
    from pipeline.workflow.synthetic_beam import distance_to_polyline
    d0 = distance_to_polyline(xy, pieces[0])[0]
    d1 = distance_to_polyline(xy, pieces[1])[0]
    leg = np.where(d0 < d1, 0, 1)
    assert np.all(np.diff(leg) >= 0)
    # the bounce is a jump of ~2 cm along the tank through the glass, not bridged by fitted points
    jump = np.hypot(*(pieces[1][0] - pieces[0][-1]))
    k = int(np.argmax(np.diff(leg)))
    assert np.hypot(*(xy[k + 1] - xy[k])) > 0.5 * jump


def test_predicted_entry_matches_truth(case):
    from pipeline import config
    cfg = config.load(case["config"])
    geo = C.predict_beam_geometry(cfg)
    pieces = case["truth"]["pieces"]
    # the predicted entry lies left of this cut image: extend the true curve to it (a parabola
    # through its first 60 px; the beam enters level, so this extrapolation errs by << 1 px)
    e, d = geo["entry_px"], geo["entry_dir"]
    x, y = pieces[0][:60].T
    assert abs(np.polyval(np.polyfit(x, y, 2), e[0]) - e[1]) < 2.0
    assert abs(d[1]) < 0.05  # the laser is level
    # the whole true centerline lies inside the predicted region (polygon of the laser plane)
    import cv2
    poly = geo["region"].astype(np.float32).reshape(-1, 1, 2)
    inside = [cv2.pointPolygonTest(poly, (float(x), float(y)), True) for pc in pieces for x, y in pc]
    assert min(inside) > -2.0


@pytest.fixture(scope="module")
def bending(tmp_path_factory):
    from pipeline.measure.centerline.bench import bending_scene_case
    return bending_scene_case(tmp_path_factory.mktemp("bending"))


# configs/bending.yaml at 800 x 500 px (tests/data/bending_scene, make_bending_scene.py): the beam
# widens from sd 1.1 px to 4.6 px along the image and skews (the gradient bends its lower part
# more); the fits are judged against the beam's own width trend along it. Rendered, as this test
# did before, with 48 sub-rays, the far third is one streak per sub-ray (completeness 0.931 clean,
# 0.926 photo): no camera sees that; the committed render has 1024 (photons every 0.4 mm), where
# the streaks are gone (docs/extraction.md, "Continuous beams"). The truth is the beam image's
# centre the fit's forward model predicts (central ray + image offset, pipeline.infer.image_offset;
# here from the clean radiance, pipeline.measure.centerline.image_centre), which lies up to 0.45 px
# off the central ray at the far end: against the central ray the clean rms would be 0.131 px.
def test_bending_scene_defaults(bending):
    for kind, rms_max in (("clean", 0.1), ("photo", 0.3)):
        r = bending[kind]
        assert r["true_length_px"] > 700
        assert r["rms_px"] < rms_max and r["completeness"] >= 0.98 and r["max_false_segment_px"] <= 5.0
        assert r["outside_image"] == 0


def test_bending_scene_truth_is_the_image_centre_not_the_central_ray(bending):
    # the truth the bars use leaves the central ray where the beam widens and skews, by the offset
    # the image-offset model predicts; the extraction follows it there, not the central ray
    from pipeline.workflow.synthetic_beam import distance_to_polyline
    truth = bending["truth"]
    (c,), (p,) = truth["central_ray"], truth["pieces"]
    d = distance_to_polyline(p, c)[0]
    assert np.max(d[p[:, 0] < 300]) < 0.05 and np.max(d[p[:, 0] > 700]) > 0.3
    cl = bending["clean_centerline"]
    xy = cl.xy()
    far = xy[:, 0] > 700
    assert np.sqrt(np.mean(distance_to_polyline(xy[far], p)[0] ** 2)) < 0.1
    assert np.sqrt(np.mean(distance_to_polyline(xy[far], c)[0] ** 2)) > 0.2


@pytest.fixture(scope="module")
def bright(tmp_path_factory):
    """configs/bouncing_258.yaml at its shipped camera (1280 x 800, fx 1500) and laser sampling.

    The beam is narrow (sigma ~1 px) and bright (full well 20000 e-: shot noise ~1 %), so the
    position error of the photo-like JPEG is dominated by demosaicing and JPEG quantisation, which
    the pixel noise model does not describe: the error floor estimated from the curve's local
    scatter (pipeline.measure.centerline.gaps._scatter_floor) must account for it.
    """
    from pipeline import config
    name = CONFIG.with_name("bouncing_258.yaml")
    cam = config.load(name)["camera"]
    return C.bench_render_case(name, tmp_path_factory.mktemp("bright"), width=cam["width"], height=cam["height"],
                               fx=cam["fx"], sub_rays=config.load(name)["render"]["sub_rays"])


def test_bright_render_standard_errors_are_honest(bright):
    r = bright["photo"]
    # without the floor the normalised residuals had sd 1.51 on this image; the bounds
    assert 0.8 <= r["normalised_residual_std"] <= 1.25
    assert r["rms_px"] < 0.3 and r["completeness"] >= 0.98 and r["max_false_segment_px"] <= 5.0
    # the floor is a real part of the error here, not a rounding of zero
    assert bright["photo_centerline"].info["unmodelled_error_floor_px"] > 0.01

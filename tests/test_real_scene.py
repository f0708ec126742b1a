"""Extraction on a cluttered lab-like photo (issue 16): tests/data/real_scene.

The photo is configs/bouncing_330.yaml rendered by rrte (800 x 500 px) with a camera rotated by
yaw 3 deg, pitch -2 deg, roll 1.2 deg, a checkerboard background seen through and around the
tank, two ArUco markers, the bottom glass's jump (the beam refracts into the glass, is totally
reflected at its underside and re-enters ~2 cm on) and the faint direct reflection there; a
steel ruler across the falling leg, a bright white reflection band across the rising leg and a
paper label beside the beam are painted into the radiance before the photo pipeline (Bayer,
noise, clipped core, JPEG).  tests/data/real_scene/make_real_scene.py made it; its truth is the
render's projected main branch, less what the ruler and the label hide (grown by three beam
sigmas), and the other Fresnel branches.

Bars (the issue's): completeness >= 0.95 of the visible beam, no valid point farther than 1 px
from it, RMS <= 0.1 px.
"""

import json
import shutil

import numpy as np
import pytest
import yaml

from pipeline import cli
from pipeline.errors import InputError
from pipeline.measure import centerline as C
from pipeline.workflow.synthetic_beam import distance_to_polyline

SCENE = C.bench.REAL_SCENE
#: The scene's true medium (configs/bouncing_330.yaml).
TRUE = {"D": 4.6e-10, "sigma0": 0.002, "h0": 0.03, "w_bottom": 0.6}


def _scene_dir(tmp_path, extract=None):
    """A copy of the scene with the given extract section in its config."""
    d = tmp_path / "scene"
    d.mkdir()
    for name in ("photo.jpg", "truth.json"):
        shutil.copy(SCENE / name, d / name)
    raw = yaml.safe_load((SCENE / "scene.yaml").read_text())
    if extract:
        raw["extract"] = extract
    (d / "scene.yaml").write_text(yaml.safe_dump(raw))
    return d


def _fit_json(path, estimates, sd=(0.02, 0.02, 0.01, 0.01)):
    """A result of rrte fit as extraction reads it: the estimates and the Laplace covariance
    (internal coordinates: ln D, sigma0, h0, w_bottom)."""
    cov = np.diag(np.asarray(sd) * np.array([1.0, 0.002, 0.002, 0.01])) ** 2
    path.write_text(json.dumps({"estimates": estimates, "converged": True, "laplace_cov": cov.tolist()}))
    return path


def _bars(r):
    assert r["true_length_px"] > 400  # both legs, less the stretches near other branches
    assert r["completeness"] >= 0.95
    assert r["points_over_1px"] == 0
    assert r["rms_px"] <= 0.1


@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    return C.real_scene_case(tmp_path_factory.mktemp("plain"))


def test_whole_visible_beam_without_guide(plain):
    _bars(plain)


def test_beam_is_followed_past_the_ruler_and_the_bottom_glass(plain):
    cl, truth = plain["centerline"], plain["truth"]
    xy = cl.xy()
    vis = truth["visible"]
    assert len(vis) == 3  # entry to ruler, ruler to the bottom, the re-entering rising leg
    # valid points on every visible piece, in beam order
    leg = np.argmin(np.array([distance_to_polyline(xy, p)[0] for p in vis]), axis=0)
    assert set(leg) == {0, 1, 2}
    assert np.all(np.diff(leg) >= 0)
    # no valid point under the ruler or the label
    import cv2
    for name in ("ruler", "label"):
        poly = np.asarray(plain["occluders"][name], np.float32).reshape(-1, 1, 2)
        assert max(cv2.pointPolygonTest(poly, (float(x), float(y)), False) for x, y in xy) < 0


@pytest.fixture(scope="module")
def guided(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("guided")
    d = _scene_dir(tmp)
    fit = _fit_json(tmp / "fit.json", TRUE)
    return C.real_scene_case(tmp, d, guide=fit)


def test_fit_guide_keeps_the_beam_and_says_why_the_rest_goes(guided):
    _bars(guided)
    cl = guided["centerline"]
    assert cl.info["guide"] == "fit MAP"
    off = [c for c in cl.candidates if c.reason.startswith("off the predicted beam (fit MAP)")]
    assert off, "the segments beside the beam must be rejected by the guide"
    truth = guided["truth"]["pieces"]
    for c in off:  # each one really lies off the true beam
        d = np.min([distance_to_polyline(c.points, p)[0] for p in truth], axis=0)
        assert np.median(d) > 5.0


def test_guide_counts_what_it_rejected(guided):
    # the sidecar's info (the workflow's report states it): every segment the guide rejected, and
    # at least their points (plus any cut off the ends of the segments it kept)
    cl = guided["centerline"]
    off = [c for c in cl.candidates if c.reason.startswith("off the predicted beam")]
    assert cl.info["guide_rejected_segments"] == len(off) > 0
    assert cl.info["guide_rejected_points"] >= sum(len(c.points) for c in off) > 0


def test_guide_keeps_every_leg_of_a_ridge_connected_through_a_turn():
    """A ridge that stays connected from one leg of the beam through a turn into the next (on the
    split scene's noise-free photos the rise, the turn at the layer and the second dive were one
    segment) leaves the tube between the legs: both legs stay live, each its own segment, and
    only the turn is cut; a run inside the tube shorter than ``min_len`` is not kept."""
    from pipeline.measure.centerline.guide import Guide, apply_guide
    from pipeline.measure.centerline.result import Candidate
    from pipeline.measure.centerline.settings import extract_config
    x = np.arange(0.0, 201.0)
    # the predicted beam: a dive to (100, 100) and a rise; its tube is guide_min_px (3 px) wide
    guide = Guide(curve=np.column_stack([x, 100.0 - np.abs(x - 100.0)]), sd=np.zeros(len(x)), source="test")
    leg1 = np.column_stack([x[:80], 100.0 - np.abs(x[:80] - 100.0) + 0.5])
    turn = np.column_stack([np.linspace(80, 120, 41), np.full(41, 60.0)])  # 20-40 px off the tube
    leg2 = np.column_stack([x[121:], 100.0 - np.abs(x[121:] - 100.0) - 0.5])
    blip = np.column_stack([np.full(6, 120.0), np.linspace(80.5, 81.5, 6)])  # back in the tube, 1 px long
    pts = np.vstack([leg1, turn, blip, turn[::-1][:5] + [0, -1], leg2])
    cands = [Candidate(pts, 0.0, 1.0, 10.0, 1.0)]
    live, overruled, counts = apply_guide(cands, [0], guide, extract_config({}), min_len=8.0)
    assert not overruled and len(live) == 2 and len(cands) == 2
    kept = [cands[i].points for i in live]
    assert np.array_equal(kept[0], leg1) and np.array_equal(kept[1], leg2)
    assert all(not cands[i].reason for i in live)
    assert counts == {"rejected_segments": 0, "rejected_points": len(pts) - len(leg1) - len(leg2)}


def test_prior_guide(tmp_path):
    r = C.real_scene_case(tmp_path, guide="prior")
    _bars(r)
    assert r["centerline"].info["guide"] == "prior"


@pytest.mark.parametrize("guide", [None, "prior"])
def test_whole_beam_at_twice_the_resolution(tmp_path, guide):
    """The same scene rendered at 1600 x 1000 px: the jump through the bottom glass is ~100 px.
    A fixed 2.5 max_gap_px (100 px) bound on that jump kept the falling leg only (completeness
    0.42, like the issue's photos); the bound now comes from the tank (2 t tan theta_g at grazing
    incidence, in px at the bottom), and the prior's predicted envelope links across it too,
    leaving the faint direct reflection and the mirror images out."""
    r = C.real_scene_case(tmp_path, guide=guide, scale=2)
    assert r["true_length_px"] > 800
    assert r["completeness"] >= 0.95
    assert r["points_over_1px"] == 0
    assert r["rms_px"] <= 0.1
    xy = r["centerline"].xy()
    rise = r["truth"]["visible"][-1]
    assert np.sum(distance_to_polyline(xy, rise)[0] < 1.0) > 0.9 * len(rise)


def test_keep_overrides_a_wrong_guide_and_drop_removes(tmp_path):
    # a wrong fit (the sugar layer 6 mm higher) puts the predicted rising leg off the photo's beam
    wrong = _fit_json(tmp_path / "wrong.json", {**TRUE, "h0": 0.036})
    (tmp_path / "w").mkdir()
    r = C.real_scene_case(tmp_path / "w", _scene_dir(tmp_path / "w"), guide=wrong)
    assert r["completeness"] < 0.9
    assert any(c.reason.startswith("off the predicted beam") for c in r["centerline"].candidates)
    # the user says where the beam is: polygons 8 px either side of the true beam
    truth = r["truth"]["pieces"]
    import cv2
    band = np.zeros((500, 800), np.uint8)
    for pc in truth:
        cv2.polylines(band, [np.round(pc).astype(np.int32).reshape(-1, 1, 2)], False, 1, 17)
    contours, _ = cv2.findContours(band, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    keep = [c.reshape(-1, 2).astype(float).tolist() for c in contours if len(c) >= 3]
    (tmp_path / "k").mkdir()
    r2 = C.real_scene_case(tmp_path / "k", _scene_dir(tmp_path / "k", extract={"keep": keep}), guide=wrong)
    _bars(r2)
    assert r2["centerline"].info["guide"] == "fit MAP (overruled by extract.keep)"
    # drop: a box around the rising leg removes it
    rise = truth[-1]
    x0, y0 = (float(v) for v in rise.min(axis=0) - 5)
    x1, y1 = (float(v) for v in rise.max(axis=0) + 5)
    (tmp_path / "dr").mkdir()
    d3 = _scene_dir(tmp_path / "dr", extract={"drop": [[[x0, y0], [x1, y0], [x1, y1], [x0, y1]]]})
    r3 = C.real_scene_case(tmp_path / "dr", d3)
    xy = r3["centerline"].xy()
    assert np.all(distance_to_polyline(xy, rise)[0] > 3.0)
    assert any(c.reason == "dropped by extract.drop" for c in r3["centerline"].candidates)
    assert r3["points_over_1px"] == 0


def test_cli_guide_and_overlay(tmp_path, capsys):
    d = _scene_dir(tmp_path)
    fit = _fit_json(tmp_path / "fit.json", TRUE)
    rc = cli.main(["extract", str(d / "photo.jpg"), "-c", str(d / "scene.yaml"), "-o", str(tmp_path / "c.csv"),
                   "--overlay", str(tmp_path / "o.png"), "--guide", str(fit)])
    assert rc == 0
    side = json.loads((tmp_path / "c.json").read_text())
    assert any(c["reason"].startswith("off the predicted beam") for c in side["rejected_candidates"])
    assert (tmp_path / "o.png").stat().st_size > 1000
    # a fit result that is not one: exit 2 with the file named
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    rc = cli.main(["extract", str(d / "photo.jpg"), "-c", str(d / "scene.yaml"), "-o", str(tmp_path / "c2.csv"),
                   "--guide", str(bad)])
    assert rc == 2
    assert "bad.json" in capsys.readouterr().err
    assert not (tmp_path / "c2.csv").exists()


@pytest.mark.parametrize("value, msg", [
    ([[[0, 0], [10, 0]]], "extract.keep[0]: a polygon needs at least 3 vertices"),
    ([[[0, 0], [10, 0], [10, "a"]]], "extract.keep[0]"),
    ({"x": 1}, "extract.keep: must be a list of polygons"),
])
def test_keep_validation(value, msg):
    with pytest.raises(InputError, match=msg.replace("[", r"\[").replace("]", r"\]")):
        C.extract_config({"keep": value})


def test_keep_in_schema(tmp_path):
    from pipeline import config
    raw = yaml.safe_load((SCENE / "scene.yaml").read_text())
    raw["extract"] = {"drop": [[[0, 0], [1, 0]]]}
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump(raw))
    with pytest.raises(InputError, match="extract.drop"):
        config.load(p)


def test_guide_photo_by_capture_time(tmp_path):
    """A series fit's MAP curve is evaluated at the photo's own time: its capture time less
    fit.start_time picks the same curve as naming its index in fit.times, and another time's
    curve differs (the layer has diffused on)."""
    from pipeline import config
    from pipeline.measure.centerline.guide import guide_from_fit
    raw = yaml.safe_load((SCENE / "scene.yaml").read_text())
    raw["fit"]["times"] = [21600.0, 86400.0, 259200.0]  # 6 h, 24 h, 72 h
    raw["fit"]["start_time"] = "2024-03-01T09:00:00"  # the photo was taken 2024-03-02T09:00:00: 24 h
    (tmp_path / "s.yaml").write_text(yaml.safe_dump(raw))
    cfg = config.load(tmp_path / "s.yaml")
    fit = _fit_json(tmp_path / "fit.json", TRUE)
    import datetime as dt
    by_time = guide_from_fit(cfg, fit, capture_time=dt.datetime(2024, 3, 2, 9, 0, 0))
    by_index = guide_from_fit(cfg, fit, photo=1)
    other = guide_from_fit(cfg, fit, photo=2)
    assert by_time.photo.startswith("t = 86400 s")
    assert np.array_equal(by_time.curve, by_index.curve)
    assert np.max(distance_to_polyline(other.curve, by_time.curve)[0]) > 5.0
    # end to end: rrte extract reads the photo's capture time (EXIF) and says which time it used
    d = _scene_dir(tmp_path)
    (d / "scene.yaml").write_text(yaml.safe_dump(raw))
    r = C.real_scene_case(tmp_path, d, guide=fit)
    _bars(r)
    assert r["centerline"].info["guide_photo"].startswith("t = 86400 s")
    with pytest.raises(InputError, match="not after fit.start_time"):
        guide_from_fit(cfg, fit, capture_time=dt.datetime(2024, 2, 1))


def test_guide_with_the_marker_pose(tmp_path):
    """With camera.pose: markers the guide's prediction is seen through the pose solved from the
    photo's own markers, and its spread carries that pose's uncertainty (two 12 mm markers fix the
    tilt to ~0.05 rad only: the solved pose here is 0.1 rad off, which a guide without the pose's
    spread turned into "no beam found")."""
    from pipeline import config
    from pipeline.measure.centerline.guide import guide_from_fit
    raw = yaml.safe_load((SCENE / "scene.yaml").read_text())
    raw["camera"] = {k: v for k, v in raw["camera"].items() if k not in ("rvec", "tvec")}
    raw["camera"]["pose"] = "markers"
    d = _scene_dir(tmp_path)
    (d / "scene.yaml").write_text(yaml.safe_dump(raw))
    fit = _fit_json(tmp_path / "fit.json", TRUE)
    r = C.real_scene_case(tmp_path, d, guide=fit)
    _bars(r)
    pose = json.loads((tmp_path / "real_scene.json").read_text())["pose_from_markers"]
    cfg = config.load(d / "scene.yaml")
    g = guide_from_fit(cfg, fit, pose=pose)
    # the same curve as a config whose camera is that pose
    raw2 = dict(raw, camera={**raw["camera"], "pose": "rvec_tvec", "rvec": pose["rvec"], "tvec": pose["tvec"]})
    (tmp_path / "fixed.yaml").write_text(yaml.safe_dump(raw2))
    fixed = guide_from_fit(config.load(tmp_path / "fixed.yaml"), fit)
    assert np.allclose(g.curve, fixed.curve, atol=1e-6)
    # and a wider spread than the fit's alone, by the pose's uncertainty
    no_cov = guide_from_fit(cfg, fit, pose={"rvec": pose["rvec"], "tvec": pose["tvec"]})
    assert np.median(g.sd) > 2.0 * np.median(no_cov.sd)


# ----------------------------------------------------------------------------- the beam a sharp layer splits
# tests/data/split_scene (make_split_scene.py): most of the beam's width goes on straight along the
# layer's top; the part that bends dives, bounces and rises twice, spreading into streaks at each turn.
# Its truth is the beam's image (the ridge of the render's own sub-rays that bend with the central
# ray, its brightest streak after each turn: pipeline.measure.centerline.fan), not the central ray.
@pytest.fixture(scope="module")
def split_truth_guided(tmp_path_factory):
    from pipeline.measure.centerline.bench import split_scene_case
    return split_scene_case(tmp_path_factory.mktemp("split"), guide="truth")


def test_split_scene_a_fit_guide_follows_the_bent_part_past_its_first_bounce(split_truth_guided):
    # from the image alone the extraction follows the straight part; a fit guide at the truth
    # predicts the bent part's image (the fan) and keeps it. With the central ray's curve as the
    # guide (before the fan) completeness was 0.003 (the ridge ~2 px off it) and the beam ended at
    # x ~ 416 px, after the first bounce; measured with the fan on the 96-sub-ray render: 0.934, 13 of
    # 601 points > 3 px; on the continuous render (8192 sub-rays, the image-centre truth) 0.977, 31 of 677
    r = split_truth_guided
    assert r["centerline"].info["guide"] == "fit MAP" and r["centerline"].info["guide_rejected_segments"] > 0
    assert r["completeness"] > 0.85
    assert r["median_px"] < 0.5 and r["points_over_3px"] < 0.05 * r["n_valid"], r["points_over_3px"]
    cl = r["centerline"]
    x = cl.x[cl.valid]
    # both bounces: valid points on all four legs (dive, rise, dive, rise) of the visible truth
    for leg in r["truth"]["visible"]:
        lo, hi = leg[:, 0].min(), leg[:, 0].max()
        assert np.sum((x >= lo) & (x <= hi)) > 0.5 * (hi - lo), (lo, hi)


def test_split_scene_points_the_image_cannot_localise_are_flagged(split_truth_guided):
    """At the turns and bounces the bent part's streaks cross and swap, and the extraction's fits
    sat on another streak (up to 14.8 px off the beam's image) as valid points. The guide's fan
    predicts where (pipeline.measure.centerline.fan: stretches that are not clear, the ridge's
    jumps between streaks, other streaks inside the fit window, the bounce tips where the spread
    beam's streak goes into the glass): those points are flagged ``streaks_unresolved``, not
    reported as wrong centres. Measured: 27 of 662 valid points over 1 px (17 over 3 px) -> 4 of
    633 (none over 3 px; the 4 at the bounce tips, 1.0-1.8 px off) -> 0 of 627 with the tips
    flagged, completeness 0.977 -> 0.973."""
    r = split_truth_guided
    cl = r["centerline"]
    unresolved = (cl.flags & C.FLAG_UNRESOLVED) != 0
    assert unresolved.any() and cl.info["guide_unresolved_points"] == int(unresolved.sum())
    assert not (cl.valid & unresolved).any()
    assert r["completeness"] >= 0.95
    assert r["n_false"] == 0, r["n_false"]  # no valid point over 1 px from the beam's image
    # the two bounce tips (the ends of the dives, pieces 0 and 2) are flagged, not left out
    xy = np.column_stack([cl.x, cl.y])
    for piece in (r["truth"]["pieces"][0], r["truth"]["pieces"][2]):
        near = np.hypot(*(xy - piece[-1]).T) <= 3.0
        assert (near & unresolved).any(), piece[-1]


# The real scene's three bars on the split scene: completeness >= 0.95 and no valid point over 1 px
# from the beam's image are checked above (measured 0.973, 0 of 627); the RMS bar (0.1 px) is
# checked against what the fit compares the points with, the photo model at the scene's parameters
# (tests/test_split_photo_model.py: 0.080 px with 2048 sub-rays). Against the clean radiance's
# centre the points lie 0.356 px RMS: the camera's blur (Bayer, demosaicing, JPEG) of this thin
# beam's edge-and-tail profile, which no photo holds and the photo model predicts (docs/extraction.md,
# "What the fit compares"). Until 2026-12-22 this was a strict xfail against the clean centre.


def test_split_scene_luma_localisation_halves_the_photo_offset(split_truth_guided, tmp_path):
    """The split scene's bent part is thin (sd 0.76 px in the clean render) with a sharp edge on one
    side and the fanned rays' tail on the other: blurring it moves its Gaussian centre towards the
    tail. The JPEG's chroma (subsampled 2 x 2, coarsely quantised) is part of the green channel;
    its luma is not. Localised on the luma (``extract.localise: luma``) the points within 1 px of
    the beam's image are centred closer to it, every leg, against the same truth (the clean
    render's centre). Measured: rms 0.356 -> 0.203 px (0.359 -> 0.207 before the points the guide
    predicts the image cannot localise were flagged), legs' mean offsets -0.34/+0.37/-0.34/+0.31
    -> -0.17/+0.19/-0.19/+0.17 px; what is left is the demosaicing's blur (docs/extraction.md)."""
    from pipeline.measure.centerline.bench import split_scene_case
    from pipeline.measure.centerline.offsets import signed_offsets

    def legs(r):
        cl = r["centerline"]
        m = cl.valid
        off, d = signed_offsets(np.column_stack([cl.x[m], cl.y[m]]), np.column_stack([cl.nx[m], cl.ny[m]]),
                                r["truth"]["visible"])
        return [np.mean(off[(d <= 1.0) & (cl.x[m] >= p[:, 0].min()) & (cl.x[m] <= p[:, 0].max())])
                for p in r["truth"]["visible"]]

    luma = split_scene_case(tmp_path, guide="truth", extract={"localise": "luma"})
    chan = split_truth_guided
    assert luma["completeness"] >= 0.95
    assert luma["rms_px"] < 0.6 * chan["rms_px"], (luma["rms_px"], chan["rms_px"])
    for a, b in zip(legs(luma), legs(chan)):  # same sign (the blur's), smaller
        assert np.sign(a) == np.sign(b) and abs(a) < 0.65 * abs(b), (a, b)


def test_a_fit_far_fainter_than_the_beam_beside_it_is_flagged():
    """On the split scene the curve crosses the second bounce on a faint line (amplitude 1/8 of
    the legs', 13 px off the beam): such fits are outliers, however well they fit. A beam that
    fades along its length is not, nor a flank fit's amplitude (left out: ``use``)."""
    from pipeline.measure.centerline.refine import _faint
    rng = np.random.default_rng(1)
    a = 1.0 + 0.05 * rng.standard_normal(429)
    a[300:329] = 0.12  # mid-curve
    use = np.ones(len(a), bool)
    assert np.array_equal(np.flatnonzero(_faint(a, use, 30)), np.arange(300, 329))
    end = np.r_[np.ones(200), np.full(30, 0.1)]  # at the curve's end: the upper percentile keeps the level
    assert np.array_equal(np.flatnonzero(_faint(end, np.ones(230, bool), 30)), np.arange(200, 230))
    fade = np.linspace(1.0, 0.05, 600)
    assert not _faint(fade, np.ones(600, bool), 30).any()
    use[300:329] = False  # flank fits of a clipped core
    assert not _faint(a, use, 30).any()


def test_luma_signal_keeps_the_channel_amplitude():
    """``localise: luma`` scales the luma to the laser channel on the beam (the centerline's
    ``intensity``, which the fit's photo model matches its exposure to), for an 8-bit photo read
    back from a JPEG and for a linear render at any radiance scale."""
    import io

    from PIL import Image

    from pipeline.imageio import _SRGB_LUT8
    from pipeline.measure.centerline.colour import _colour_signals
    from pipeline.render.photo import jpeg_bytes, to_srgb8
    from pipeline.render.render import laser_rgb
    x = np.arange(96.0)
    prof = 0.6 * np.exp(-0.5 * ((x - 47.3) / 1.5) ** 2)
    img = np.repeat(prof[None, :, None] * laser_rgb(5.32e-7)[None, None, :] / 1.3, 32, 0) + 0.01
    with Image.open(io.BytesIO(jpeg_bytes(to_srgb8(img, exposure=1.0), 90))) as im:
        photo = _SRGB_LUT8[np.asarray(im.convert("RGB"))]
    for k, image in ((1.0, photo), (1e-3, img), (1e3, img)):
        image = (image * k).astype(np.float32)
        _, luma, _ = _colour_signals(image, C.extract_config({"localise": "luma"}), "x")
        _, chan, _ = _colour_signals(image, C.extract_config({}), "x")
        peak = lambda a: float(np.median(a[:, 47] - a[:, 5]))  # noqa: E731
        assert peak(luma) == pytest.approx(peak(chan), rel=0.05), k


def test_localise_setting_is_checked():
    with pytest.raises(InputError, match="extract.localise"):
        C.extract_config({"localise": "blue"})


def test_fan_predicts_where_the_bent_part_of_a_split_beam_is_bright():
    """The guide's curve is the beam's image from a fan of sub-rays (pipeline.measure.centerline.fan),
    not the central ray's: on the split scene the photo is brighter along the fan's ridge than
    along the central ray (which lies ~2 px beside the bent part's streak on the first dive and
    ~40 px beside it on the second); on a smooth profile (the real scene) the ridge is the central
    ray's curve to a few hundredths of a pixel."""
    from pipeline import config
    from pipeline.imageio import read_image
    from pipeline.infer.forward import build_forward_model
    from pipeline.measure.centerline.fan import beam_image, guide_fan
    from pipeline.measure.centerline.bench import SPLIT_SCENE

    def along(img, pts):
        import cv2
        g = np.ascontiguousarray(img[:, :, 1], np.float32)
        return cv2.remap(g, pts[:, 0].astype(np.float32).reshape(1, -1), pts[:, 1].astype(np.float32).reshape(1, -1),
                         cv2.INTER_LINEAR).ravel()

    cfg = config.load(SPLIT_SCENE / "scene.yaml")
    fm = build_forward_model(cfg)
    ridge, _, _ = beam_image(fm, {}, 0, cfg, fan=guide_fan(cfg))  # the guide's fan
    central = fm({})
    img, _ = read_image(SPLIT_SCENE / "photo.jpg")
    for lo, hi in ((5.0, 115.0), (170.0, 320.0), (400.0, 530.0), (590.0, 760.0)):  # the dives and rises
        r = ridge[(ridge[:, 0] >= lo) & (ridge[:, 0] <= hi)]
        c = central[(central[:, 0] >= lo) & (central[:, 0] <= hi)]
        assert len(r) > 50
        assert np.median(along(img, r)) > 1.2 * np.median(along(img, c)), (lo, hi)
    # the central ray leaves the bright streak after its first turn
    assert np.median(distance_to_polyline(ridge[(ridge[:, 0] > 400) & (ridge[:, 0] < 530)], central)[0]) > 10.0
    cfg = config.load(SCENE / "scene.yaml")
    fm = build_forward_model(cfg)
    ridge, _, _ = beam_image(fm, {}, 0, cfg)
    d = distance_to_polyline(ridge[(ridge[:, 0] > 0) & (ridge[:, 0] < 800)], fm({}))[0]
    assert np.median(d) < 0.02 and np.percentile(d, 95) < 0.05

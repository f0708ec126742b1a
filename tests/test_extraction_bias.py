"""The signed offset of the extraction from the true beam on the default experiment's photo (issue 17).

data_synthetic/lab_series/photo_0.jpg (12 h, the sharpest profile of the series: the beam widens
from sigma 0.8 px to 2.9 px on its second descent) is extracted with the experiment's config, as
the workflow does. The truth is the render's central ray seen by the render's camera
(photo_0.yaml), here through the fit's forward model at the true parameters: it agrees with the
renderer's own truth projection (pipeline.render.truth) to 0.003 px RMS, 0.02 px at most (measured
for issue 17, at 257, 1025 and 4097 profile nodes alike), far below the offsets tested.

The bound on a stretch's mean offset comes from the centerline's own standard errors
(:func:`pipeline.measure.centerline.offsets.offset_summary`: ``median(sigma_perp) / sqrt(length /
10 px)``), three of them: an offset beyond it is a bias the likelihood counts as evidence. Before
issue 17 nothing compared the sign of the offsets: the RMS checks passed while the widening stretch
sat +0.09 px off the central ray and moved the series fit's D by +0.16 % (with the exact camera,
the other photos' points replaced by the truth plus white noise). The offset is the beam's own
(the renderer's clean image has it too): the forward model's central ray is not where a widening
beam's image is centred. rrte fit predicts that centre's offset at the MAP and corrects the points
(pipeline.infer.image_offset); the second test checks the corrected points on the widening stretch.
"""

from pathlib import Path

import numpy as np
import pytest

from pipeline import config
from pipeline.infer import forward
from pipeline.measure import centerline as C
from pipeline.measure.centerline.offsets import offset_summary, signed_offsets

DATA = Path(__file__).resolve().parents[1] / "data_synthetic" / "lab_series"
#: fitted widths (px) of the narrow beam and of its widening stretch; the beam starts at ~0.8 px
NARROW_PX, WIDE_PX = 1.3, 1.8


@pytest.fixture(scope="module")
def photo0(tmp_path_factory):
    exp = DATA / "experiment.yaml"
    csv = tmp_path_factory.mktemp("bias") / "p0.csv"
    cl = C.extract_file(DATA / "photo_0.jpg", config.load(exp), csv,
                        config_source=str(exp))
    truth = forward.ForwardModel(config.load(DATA / "photo_0.yaml"))({}, 0)  # true medium, render camera
    m = cl.valid
    off, dist = signed_offsets(np.column_stack([cl.x[m], cl.y[m]]), np.column_stack([cl.nx[m], cl.ny[m]]), [truth])
    # the valid points are on the true beam (no other branch in this photo); the last one or two,
    # where the beam leaves the image, may lie ~1 px off: left out as the bench's match_px does
    on = dist < 1.0
    assert on.mean() > 0.99
    return {"s": cl.s[m][on], "off": off[on], "sigma": cl.sigma_perp[m][on], "width": cl.width[m][on],
            "xy": np.column_stack([cl.x[m], cl.y[m]])[on], "normal": np.column_stack([cl.nx[m], cl.ny[m]])[on],
            "csv": csv}


def test_narrow_beam_centre_is_unbiased(photo0):
    narrow = photo0["width"] < NARROW_PX
    r = offset_summary(photo0["s"][narrow], photo0["off"][narrow], photo0["sigma"][narrow])
    # measured: 770 points (770 px of arc), mean +0.010 px, bound 3 x 0.0082 px
    assert r["n"] > 600
    assert abs(r["mean_px"]) < 3.0 * r["se_px"], r


def test_corrected_widening_beam_centre_is_the_central_ray(photo0):
    """The extraction less the image offset the renderer predicts (pipeline.infer.image_offset, at
    the true parameters and the render camera: the forward model's own inputs) is centred on the
    central ray on the widening stretch, where the uncorrected extraction is not."""
    from pipeline.infer.image_offset import centerline_geometry, predict_offsets

    wide = photo0["width"] >= WIDE_PX
    raw = offset_summary(photo0["s"][wide], photo0["off"][wide], photo0["sigma"][wide])
    assert raw["n"] > 50
    # measured: +0.087 px, bound 3 x 0.023 px: the uncorrected stretch fails the bound below
    assert raw["mean_px"] > 3.0 * raw["se_px"], raw
    # the prediction models the photo as the CSV and its sidecar describe it (amplitudes, flags, JPEG)
    g = centerline_geometry(photo0["csv"])
    sel = np.abs(g["s"][:, None] - photo0["s"][wide][None, :]).argmin(axis=0)  # the CSV rounds s
    assert np.abs(g["s"][sel] - photo0["s"][wide]).max() < 0.01
    geom = {k: (v[sel] if isinstance(v, np.ndarray) else v) for k, v in g.items()}
    pred = predict_offsets(config.load(DATA / "photo_0.yaml"), {}, 0, geom)
    assert np.isfinite(pred).mean() > 0.95
    ok = np.isfinite(pred)
    r = offset_summary(photo0["s"][wide][ok], photo0["off"][wide][ok] - pred[ok], photo0["sigma"][wide][ok])
    assert abs(r["mean_px"]) < 3.0 * r["se_px"], (r, float(np.mean(pred[ok])))


def test_widening_is_seen_from_the_widths_alone(photo0):
    from pipeline.measure.centerline.offsets import widening
    from pipeline.workflow.report import PhotoCenterline, widening_warnings

    s = np.arange(600.0)
    assert widening(s, np.full(600, 0.8)) is None
    spike = np.full(600, 0.8)
    spike[300:305] = 5.0  # five odd fits are not a widening beam
    assert widening(s, spike) is None
    grow = np.where(s < 450, 0.8, 0.8 + (s - 450) / 150 * 1.6)  # 0.8 -> 2.4 px over the last 150 px
    w = widening(s, grow)
    assert w["narrow_px"] == pytest.approx(0.8) and w["length_px"] == pytest.approx(75, abs=3)  # s >= 525: twice 0.8 px
    # lab_series photo 0 widens 0.7 -> 2.9 px: the report names it (the offset there: the test above)
    pc = PhotoCenterline(path=Path("p0.csv"), s=photo0["s"], points=np.zeros((len(photo0["s"]), 2)),
                         sigma=np.ones((len(photo0["s"]), 2)), flagged=np.zeros((0, 2)), sidecar=None,
                         sidecar_path=None, width=photo0["width"])
    text = widening_warnings([pc])
    assert len(text) == 1 and text[0].startswith("photo 0: the beam widens")
    # with the fit's image-offset correction the sentence says so (and what it relies on)
    fixed = widening_warnings([pc], corrected=True)
    assert len(fixed) == 1 and "fit.image_offsets" in fixed[0] and "beam model" in fixed[0]
    assert widening_warnings([PhotoCenterline(path=Path("p.csv"), s=s, points=np.zeros((600, 2)), sigma=np.ones((600, 2)),
                                              flagged=np.zeros((0, 2)), sidecar=None, sidecar_path=None,
                                              width=np.full(600, 0.8))]) == []

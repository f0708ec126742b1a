"""What the fit compares on the split scene: the photo's extracted centres against the fit's photo
model at the scene's own parameters (issue 16).

On tests/data/split_scene the extraction lies ~0.35 px from the clean radiance's centre (the truth),
the sign following the leg: the Bayer mosaic, its demosaicing and the JPEG blur the thin beam's
edge-and-tail profile and move its Gaussian centre towards the tail (docs/extraction.md). No photo
holds the clean centre; the fit compares the extraction with its photo model's prediction
(:mod:`pipeline.infer.photo_offset`: the band rendered, exposed, mosaiced, noisy, demosaiced, JPEG'd
and fitted by the extractor's two passes). That prediction must hold the blur's shift and put the
centre where the extractor put it.

Measured (2026-12-22, load ~2, 2048 sub-rays; model seeds 0 and 1): extracted minus predicted RMS
0.080 / 0.077 px (4096 sub-rays: 0.080), legs' means -0.027/+0.043/-0.028/+0.024 and
-0.025/+0.041/-0.032/+0.028 px; against the truth the same points lie 0.352 px RMS, legs
-0.34/+0.37/-0.34/+0.31; the model's own shift (predicted minus truth) -0.31/+0.33/-0.30/+0.29 px.
Before the model fitted the extractor's two passes and matched its exposure on its own photo (one
fit at the CSV's points and widths, the exposure from the clean radiance's amplitudes): RMS 0.103 px,
legs -0.086/+0.064/-0.074/+0.074, shift -0.25/+0.31/-0.25/+0.24. The case takes ~22 s (load 2.4; the
model 18 s of it), one module fixture.
"""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def photo_model(tmp_path_factory):
    from pipeline.measure.centerline.bench import split_scene_photo_model_case

    return split_scene_photo_model_case(tmp_path_factory.mktemp("split_photo_model"), sub_rays=2048)


def test_the_photo_model_puts_the_split_beams_centre_where_the_extractor_does(photo_model):
    r = photo_model
    assert r["n"] > 0.9 * r["n_near"] and r["n"] > 500, (r["n"], r["n_near"])
    # the real scene's bar (0.1 px), met by 0.02 px (two model seeds and 4096 sub-rays: 0.077-0.080);
    # a model without the blur is at the truth's 0.355
    assert r["rms_px"] <= 0.1, r["rms_px"]
    assert r["rms_px"] < 0.35 * r["rms_px_truth"], (r["rms_px"], r["rms_px_truth"])
    # no leg keeps the blur's shift: measured at most 0.043 px (0.086 before the two passes)
    assert np.max(np.abs(r["leg_means_px"])) < 0.06, r["leg_means_px"]


def test_the_photo_model_holds_the_blurs_shift_on_every_leg(photo_model):
    # the prediction itself moves off the clean centre as the photo does, the leg's sign, most of the
    # way: measured 0.29-0.33 px of the photo's 0.31-0.37 px (the model's clean radiance's centre:
    # at most 0.05 px; the model before its two passes and second exposure match: 0.24-0.31 px)
    r = photo_model
    for model, photo in zip(r["model_leg_means_px"], r["leg_means_px_truth"]):
        assert np.sign(model) == np.sign(photo) and abs(model) > 0.2, (model, photo)

"""Make the "sharp profile that splits the beam" test scene of issue 16 (run from the repository
root):

    python tests/data/split_scene/make_split_scene.py          # scene.yaml, photo.jpg, truth.json
    python tests/data/split_scene/make_split_scene.py --truth  # truth.json again, from the committed scene

configs/bouncing_330.yaml an hour after pouring a sharp layer (sigma0 0.1 mm, 60 s of diffusion)
with the laser at 30.6 mm, just above the layer's top, and a 1.6 mm waist: the lower part of the
beam's width bends down into the layer, the upper part goes on nearly straight. Rendered by ``rrte
simulate`` at 800 x 500 px (fx 1500, the default look-at camera) with SUB_RAYS laser sub-rays,
photons every SPACING m along each, and written as a photo (Bayer, noise, JPEG;
:func:`pipeline.render.photo.write_photo`). With 96 sub-rays (as this scene was rendered before) the
bent part is streaks of a few sub-rays at every turn, which no camera sees; the Gaussian centre of
the clean radiance across the beam at 192 points of its visible stretches, with 2048 and 4096
sub-rays, lies 0.070 and 0.067 px rms (max 0.57, 0.81 px) from 8192's, 96's 0.30 px rms (max
1.8 px). The render of 8192: 25.2 M photons, 11.0 GB peak memory, 16 min wall at load ~7 (34 % of
two cores; 525 s the camera stage).

Written next to this script: ``scene.yaml``, ``photo.jpg`` and ``truth.json``, in the format of
tests/data/real_scene.  ``pieces`` is the beam's image: the Gaussian centre of the render's clean
radiance across the beam (:func:`pipeline.measure.centerline.image_centre.image_centre`: what the
forward model with its image offset predicts, measured on the dense render), along the ridge of
the guide's fan of sub-rays that bends with the central ray, following its brightest streak at
every turn (which streak is the beam: :func:`pipeline.measure.centerline.fan.beam_image`,
docs/extraction.md "A beam that splits"), within the image, where that centre lies within a sd of
the ridge, less the turns and bounces where its streaks cross (pieces under
``fan.MIN_PIECE_PX``); ``visible`` its stretches farther than two FWHM from the part of the beam
that went on (where the bent part parts from it and turns back into it the image cannot tell them
apart: left out of completeness, as an occluder's stretch is in the real scene); ``central_ray``
the render's true central-ray pieces (px, from the EXR header's ``truth.beam_px``), which the bent
part's ridge leaves (by ~2 px on the first dive, ~40 px on the second); ``others`` the central
ray's other Fresnel branches (:func:`pipeline.measure.centerline.render_truth`).
``rrte bench extract`` reports ``completeness_split_scene`` (and ``_prior_guide``) on it.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import yaml

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[2]
sys.path.insert(0, str(ROOT))

from pipeline import cli, config  # noqa: E402
from pipeline.imageio import read_exr  # noqa: E402
from pipeline.measure.centerline import render_truth  # noqa: E402
from pipeline.render import photo  # noqa: E402

#: laser sub-rays and photon spacing (m) of the render: a continuous beam (module docstring)
SUB_RAYS, SPACING = 8192, 4e-4


def scene_config() -> dict:
    raw = yaml.safe_load((ROOT / "configs" / "bouncing_330.yaml").read_text())
    raw["name"] = "split_scene"
    raw["description"] = "a sharp layer (sigma0 0.1 mm, 60 s) under a wide beam (waist 1.6 mm at 30.6 mm): the beam splits (issue 16)"
    raw["medium"].update({"sigma0": 1.0e-4, "time": 60.0})
    raw["laser"].update({"position": [-0.05, 0.05, 0.0306], "waist": 0.0016})
    raw["camera"] = {"width": 800, "height": 500, "fx": 1500.0}
    # max_memory_gb: the renderer's estimate assumes 4 branches of the tracer's whole max_length per
    # sub-ray (25.7 GiB here); the render's peak resident memory was 11.0 GB (25.2 M photons)
    raw.setdefault("render", {}).update({"sub_rays": SUB_RAYS, "photon_spacing": SPACING, "max_memory_gb": 32.0})
    raw["photo"] = {"capture_time": "2024-03-01T10:01:00", "seed": 3}
    # priors for --guide prior (wide about the truth: a guide, not the answer)
    raw["fit"] = {"parameters": {
        "D": {"prior": "loguniform", "lower": 1.5e-10, "upper": 2.0e-9, "scale": "log", "unit": "m^2/s"},
        "sigma0": {"prior": "uniform", "lower": 0.00005, "upper": 0.001, "unit": "m"},
        "h0": {"prior": "normal", "mu": 0.03, "sigma": 0.0005, "lower": 0.028, "upper": 0.032, "unit": "m"}},
        "times": [60.0]}
    return raw


def beam_truth(cfg: dict) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The beam's image: the Gaussian centre of the render's clean radiance across the beam
    (:func:`pipeline.measure.centerline.image_centre.image_centre`) along the ridge of the guide's
    fan at the scene's own parameters (which streak is the beam:
    :func:`pipeline.measure.centerline.fan.beam_image` with :func:`~pipeline.measure.centerline.fan.guide_fan`;
    a fan of 1024 sub-rays takes another streak, 35-67 px away, on most of the beam), every 1 px,
    cut to the image and to where that centre is found within a sd of the ridge, its pieces of at least MIN_PIECE_PX (``pieces``), and their
    stretches clear of the part of the beam that went on (``visible``: where the image can tell
    the bent part from it)."""
    from pipeline.infer.forward import build_forward_model
    from pipeline.measure.centerline.bench import _split_visible
    from pipeline.measure.centerline.fan import MIN_PIECE_PX, beam_image, guide_fan
    from pipeline.measure.centerline.image_centre import image_centre
    ridge, _, clear = beam_image(build_forward_model(cfg), {}, 0, cfg, fan=guide_fan(cfg))
    ridge, clear = ridge[::2], clear[::2]  # its rows are 0.5 px apart
    W, H = cfg["camera"]["width"], cfg["camera"]["height"]
    inside = (ridge[:, 0] >= -0.5) & (ridge[:, 0] <= W - 0.5) & (ridge[:, 1] >= -0.5) & (ridge[:, 1] <= H - 0.5)
    # the centre along each stretch of the ridge between its jumps (normals within a stretch)
    pts = np.full_like(ridge, np.nan)
    runs = _runs(ridge, inside)
    if runs:
        from pipeline.measure.centerline.image_centre import curve_normals
        idx = np.concatenate(runs)
        pts[idx] = image_centre(cfg, ridge[idx], normals=np.concatenate([curve_normals(ridge[r]) for r in runs]))[0]
    found = inside & np.all(np.isfinite(pts), axis=1)

    def long(pieces):
        return [p for p in pieces if np.hypot(*np.diff(p, axis=0).T).sum() >= MIN_PIECE_PX]

    pieces = long(_split_visible(pts, found))
    row = {tuple(r): i for i, r in enumerate(pts) if found[i]}
    kept = np.zeros(len(pts), bool)
    for p in pieces:
        kept[[row[tuple(r)] for r in p]] = True
    return pieces, long(_split_visible(pts, kept & clear))  # the clear stretches of the kept pieces


def _runs(pts: np.ndarray, ok: np.ndarray, jump: float = 3.0) -> list[np.ndarray]:
    """Index runs of ``ok`` rows with steps of at most ``jump`` px."""
    idx = np.flatnonzero(ok & np.all(np.isfinite(pts), axis=1))
    if len(idx) < 2:
        return []
    brk = np.flatnonzero((np.diff(idx) > 1) | (np.hypot(*np.diff(pts[idx], axis=0).T) > jump))
    return [r for r in np.split(idx, brk + 1) if len(r) >= 2]


def main() -> int:
    raw = scene_config()
    cfg_path = HERE / "scene.yaml"
    if sys.argv[1:] == ["--truth"]:  # the committed scene's truth again (no render)
        cfg = config.load(cfg_path)
        old = json.loads((HERE / "truth.json").read_text())
        out = {"central_ray": old.get("central_ray", old["pieces"]), "others": old["others"]}
    else:
        cfg_path.write_text("# Made by make_split_scene.py; do not edit by hand.\n" + yaml.safe_dump(raw, sort_keys=False))
        cfg = config.load(cfg_path)
        keep = Path(sys.argv[1]) if len(sys.argv) > 1 else None  # reuse a render: make_split_scene.py RENDER.exr
        with tempfile.TemporaryDirectory() as td:
            exr = keep or Path(td) / "scene.exr"
            if not exr.is_file():
                rc = cli.main(["simulate", str(cfg_path), "-o", str(exr), "--photo", str(HERE / "photo.jpg")])
                if rc:
                    return rc
            truth = render_truth(exr, cfg)
            if keep is not None:  # the photo of a kept render
                chans, _ = read_exr(exr)
                photo.write_photo(HERE / "photo.jpg", np.stack([chans["R"], chans["G"], chans["B"]], -1), cfg)
        out = {"central_ray": [np.round(p, 3).tolist() for p in truth["pieces"]],
               "others": [np.round(p, 3).tolist() for p in truth["others"]]}
    pieces, visible = beam_truth(cfg)
    out["pieces"] = [np.round(p, 3).tolist() for p in pieces]
    out["visible"] = [np.round(p, 3).tolist() for p in visible]
    out["occluders"] = {}  # nothing hides the beam (real_scene_case's format)
    (HERE / "truth.json").write_text(json.dumps(out))
    print(f"{HERE}: truth.json ({len(out['pieces'])} pieces of the beam's image, {len(out['central_ray'])} of the "
          f"central ray, {len(out['others'])} other branches)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

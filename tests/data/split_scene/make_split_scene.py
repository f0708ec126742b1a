"""Make the "sharp profile that splits the beam" test scene of issue 16 (run from the repository
root):

    python tests/data/split_scene/make_split_scene.py          # scene.yaml, photo.jpg, truth.json
    python tests/data/split_scene/make_split_scene.py --truth  # truth.json again, from the committed scene

configs/bouncing_330.yaml an hour after pouring a sharp layer (sigma0 0.1 mm, 60 s of diffusion)
with the laser at 30.6 mm, just above the layer's top, and a 1.6 mm waist: the lower part of the
beam's width bends down into the layer, the upper part goes on nearly straight. Rendered by ``rrte
simulate`` at 800 x 500 px (fx 1500, 96 laser sub-rays, the default look-at camera) and written as
a photo (Bayer, noise, JPEG; :func:`pipeline.render.photo.write_photo`).

Written next to this script: ``scene.yaml``, ``photo.jpg`` and ``truth.json``, in the format of
tests/data/real_scene.  ``pieces`` is the beam's image:
the ridge of the bundle of the render's own sub-rays (``render.sub_rays``, ``render.seed``) that
bends with the central ray, following its brightest streak at every turn, projected by the
forward model at the scene's parameters (:func:`pipeline.measure.centerline.fan.beam_image`,
docs/extraction.md "A beam that splits"), within the image, less the turns and bounces where its
streaks cross (pieces under ``fan.MIN_PIECE_PX``); ``visible`` its stretches farther than two FWHM from
the part of the beam that went on (where the bent part parts from it and turns back into it the
image cannot tell them apart: left out of completeness, as an occluder's stretch is in the real
scene); ``central_ray`` the render's true
central-ray pieces (px, from the EXR header's ``truth.beam_px``), which the bent part's ridge
leaves (by ~2 px on the first dive, ~40 px on the second); ``others`` the central ray's other
Fresnel branches (:func:`pipeline.measure.centerline.render_truth`).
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


def scene_config() -> dict:
    raw = yaml.safe_load((ROOT / "configs" / "bouncing_330.yaml").read_text())
    raw["name"] = "split_scene"
    raw["description"] = "a sharp layer (sigma0 0.1 mm, 60 s) under a wide beam (waist 1.6 mm at 30.6 mm): the beam splits (issue 16)"
    raw["medium"].update({"sigma0": 1.0e-4, "time": 60.0})
    raw["laser"].update({"position": [-0.05, 0.05, 0.0306], "waist": 0.0016})
    raw["camera"] = {"width": 800, "height": 500, "fx": 1500.0}
    raw.setdefault("render", {}).update({"sub_rays": 96})
    raw["photo"] = {"capture_time": "2024-03-01T10:01:00", "seed": 3}
    # priors for --guide prior (wide about the truth: a guide, not the answer)
    raw["fit"] = {"parameters": {
        "D": {"prior": "loguniform", "lower": 1.5e-10, "upper": 2.0e-9, "scale": "log", "unit": "m^2/s"},
        "sigma0": {"prior": "uniform", "lower": 0.00005, "upper": 0.001, "unit": "m"},
        "h0": {"prior": "normal", "mu": 0.03, "sigma": 0.0005, "lower": 0.028, "upper": 0.032, "unit": "m"}},
        "times": [60.0]}
    return raw


def beam_truth(cfg: dict) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The beam's image: the fan's ridge at the scene's own parameters, cut to the image, its
    pieces of at least MIN_PIECE_PX (``pieces``), and their stretches clear of the part of the
    beam that went on (``visible``: where the image can tell the bent part from it)."""
    from pipeline.infer.forward import build_forward_model
    from pipeline.measure.centerline.bench import _split_visible
    from pipeline.measure.centerline.fan import MIN_PIECE_PX, beam_image
    pts, _, clear = beam_image(build_forward_model(cfg), {}, 0, cfg)
    W, H = cfg["camera"]["width"], cfg["camera"]["height"]
    inside = (pts[:, 0] >= -0.5) & (pts[:, 0] <= W - 0.5) & (pts[:, 1] >= -0.5) & (pts[:, 1] <= H - 0.5)

    def long(pieces):
        return [p for p in pieces if np.hypot(*np.diff(p, axis=0).T).sum() >= MIN_PIECE_PX]

    pieces = long(_split_visible(pts, inside))
    row = {tuple(r): i for i, r in enumerate(pts)}
    kept = np.zeros(len(pts), bool)
    for p in pieces:
        kept[[row[tuple(r)] for r in p]] = True
    return pieces, long(_split_visible(pts, kept & clear))  # the clear stretches of the kept pieces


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

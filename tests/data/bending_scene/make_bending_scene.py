"""Make the widening-beam test scene (configs/bending.yaml at 800 x 500 px), run from the repository root:

    python tests/data/bending_scene/make_bending_scene.py          # scene.yaml, clean.exr, photo.jpg, truth.json
    python tests/data/bending_scene/make_bending_scene.py --truth  # truth.json again, from the committed render

configs/bending.yaml rendered by ``rrte simulate`` at 800 x 500 px (fx 1500, the default look-at
camera): the beam widens from sd 1.1 px to 4.6 px along the image and skews (the gradient bends
its lower part more).  Rendered with SUB_RAYS laser sub-rays, photons every SPACING m along each:
with 48 sub-rays (as this scene was rendered in the test before) the far third of the beam is one
streak per sub-ray, which no camera sees; measured on the clean radiance across the beam at 33
points from x = 300 to 780 px (docs/extraction.md, "Continuous beams"), the deepest dip between
two streaks is 54 % of the fainter one with 48 sub-rays, 27 % with 96, 29 % with 384, 2-3 % with
768 and none with 1024, whose Gaussian centres agree with 3072 sub-rays' to 0.01 px.  Photons
every 0.4 mm (the default 0.1 mm) cost 2.5x the default render's photons, not 10x: with a
thousand sub-rays at random phases the gather's ripple along the beam averages out.

Written next to this script: ``scene.yaml`` (the config), ``clean.exr`` (the render, its R, G, B
channels and header), ``photo.jpg`` (Bayer, noise, clipped core, JPEG;
:func:`pipeline.render.photo.write_photo`) and ``truth.json``: ``central_ray`` the render's
central-ray pieces (``truth.beam_px``), ``pieces`` the beam image's centre along them (the
Gaussian centre of the renderer's clean radiance across the beam,
:func:`pipeline.measure.centerline.image_centre.image_centre`: what the forward model with its
image offset predicts, :mod:`pipeline.infer.image_offset`), ``visible`` the same and ``others``
the other Fresnel branches (:func:`pipeline.measure.centerline.render_truth`).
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
from pipeline.imageio import read_exr, write_exr  # noqa: E402
from pipeline.measure.centerline import render_truth  # noqa: E402
from pipeline.measure.centerline.image_centre import image_centre  # noqa: E402

SUB_RAYS, SPACING = 1024, 4e-4
#: OpenEXR's own header attributes (written by it, not passed on)
_RESERVED = {"channels", "compression", "dataWindow", "displayWindow", "lineOrder", "pixelAspectRatio",
             "screenWindowCenter", "screenWindowWidth", "type"}


def scene_config() -> dict:
    raw = yaml.safe_load((ROOT / "configs" / "bending.yaml").read_text())
    raw["name"] = "bending_scene"
    raw["camera"] = {"width": 800, "height": 500, "fx": 1500.0}
    raw["render"] = {"sub_rays": SUB_RAYS, "photon_spacing": SPACING}
    return raw


def truth_pieces(cfg: dict, central: list[np.ndarray]) -> list[np.ndarray]:
    """The beam image's centre along each central-ray piece, cut where it is not measured."""
    out = []
    for pc in central:
        c, _, _ = image_centre(cfg, pc)
        ok = np.all(np.isfinite(c), axis=1)
        for run in np.split(np.arange(len(c)), np.flatnonzero(np.diff(ok.astype(int)) != 0) + 1):
            if ok[run[0]] and len(run) >= 2:
                out.append(c[run])
    return out


def main() -> int:
    cfg_path = HERE / "scene.yaml"
    exr = HERE / "clean.exr"
    if sys.argv[1:] != ["--truth"]:
        cfg_path.write_text("# Made by make_bending_scene.py; do not edit by hand.\n"
                            + yaml.safe_dump(scene_config(), sort_keys=False))
        with tempfile.TemporaryDirectory() as td:
            full = Path(td) / "scene.exr"
            rc = cli.main(["simulate", str(cfg_path), "-o", str(full), "--photo", str(HERE / "photo.jpg")])
            if rc:
                return rc
            chans, attrs = read_exr(full)  # R, G, B only: what extraction reads (a third of the file)
            keep = {k: v for k, v in attrs.items() if isinstance(v, str) and k not in _RESERVED}
            write_exr(exr, {k: chans[k] for k in ("R", "G", "B")}, keep)
    cfg = config.load(cfg_path)
    truth = render_truth(exr, cfg)
    pieces = truth_pieces(cfg, truth["pieces"])
    out = {"central_ray": [np.round(p, 3).tolist() for p in truth["pieces"]],
           "pieces": [np.round(p, 3).tolist() for p in pieces],
           "visible": [np.round(p, 3).tolist() for p in pieces],
           "others": [np.round(p, 3).tolist() for p in truth["others"]], "occluders": {}}
    (HERE / "truth.json").write_text(json.dumps(out))
    print(f"{HERE}: truth.json ({len(pieces)} pieces of the beam image's centre)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Generate the committed synthetic experiment in ``data_synthetic/`` (the default workflow's data).

A photo-like time series of the paper's bouncing scene (laser 3.30 cm; Ament et al. 2014) at
three elapsed times, with a true initial mixing width sigma0 the fit does not know, so that D and
sigma0 are separable only through the time series (D t + sigma0^2/2 is all one photo sees;
DESIGN.md "Physics"). Each photo is rendered by ``rrte simulate --photo`` from a per-photo config
this module writes; the truth, the experiment config (with honest priors) and synthetic ChArUco
calibration views come from here too.

Subcommands (``python -m pipeline.workflow.synthetic SUB ...``), each one Snakemake job:

- ``setup OUTDIR``: ``experiment.yaml``, ``truth.json``, ``photo_<k>.yaml`` for every photo;
- ``charuco OUTDIR``: ``calibration/view_<i>.png`` ChArUco views through the experiment's lens.
"""

from __future__ import annotations

import argparse
import copy
import datetime as dt
import json
import sys
from pathlib import Path
from typing import Any, Sequence

import yaml

from ..atomic import atomic_path, write_text
from ..config import read_yaml, validate

ROOT = Path(__file__).resolve().parents[2]
BASE_CONFIG = ROOT / "configs" / "bouncing_330.yaml"
DAY = 86400.0

#: The experiment: what a person would have measured (prior centres) and what is true.
#: sigma0 is the hidden one (a 3 mm mixing width from pouring the water onto the syrup). D is a
#: constant D at the dilute value (REFERENCES.md 2: 5.2e-10 m^2/s at infinite dilution, 25 C,
#: [CRC 57th ed.]), deliberately not the base config's 4.6e-10.
SERIES: dict[str, Any] = {
    "name": "bouncing_series",
    "start_time": "2024-03-01T09:00:00",
    "times_s": [1.0 * DAY, 1.5 * DAY, 2.0 * DAY],
    "truth": {"D": 5.2e-10, "sigma0": 0.003, "h0": 0.030, "w_bottom": 0.60},
    "camera": {"width": 1280, "height": 800, "fx": 1600.0},
    # a clipped core (saturation 1.3) as in real laser photos; JPEG quality 70 (the extractor's
    # noise model fails on these renders at quality >= 85, reported to the extract stage)
    "photo": {"saturation": 1.3, "jpeg_quality": 70, "read_noise": 4.0, "ambient": 0.01},
    "render": {"sub_rays": 96},
}


def _iso(t: dt.datetime) -> str:
    return t.strftime("%Y-%m-%dT%H:%M:%S")


def capture_times(start: str, times_s: Sequence[float]) -> list[str]:
    """EXIF capture times ``start + t`` (ISO 8601, seconds) of photos taken ``times_s`` after ``start``."""
    t0 = dt.datetime.fromisoformat(start)
    return [_iso(t0 + dt.timedelta(seconds=float(t))) for t in times_s]


def photo_configs(base: dict, spec: dict = SERIES) -> list[dict]:
    """The scene config of each photo: the base scene at the true profile and the photo's time.

    Every photo gets its own noise and render seeds, as independent exposures would.
    """
    out = []
    for k, (t, when) in enumerate(zip(spec["times_s"], capture_times(spec["start_time"], spec["times_s"]))):
        c = copy.deepcopy(base)
        c["name"] = spec["name"]
        c["description"] = f"{spec['name']}: photo {k}, {t / 3600:g} h after the layers were poured (true profile)"
        c["medium"].update({**spec["truth"], "time": float(t)})
        c["camera"] = {**c.get("camera", {}), **spec["camera"]}
        c["render"] = {**c.get("render", {}), **spec["render"], "seed": 11 + k}
        c["photo"] = {**c.get("photo", {}), **spec["photo"], "capture_time": when, "seed": 101 + k}
        out.append(c)
    return out


def fit_section(spec: dict = SERIES) -> dict:
    """The ``fit`` section of the experiment: priors a person could defend before seeing the beam.

    - D: log-uniform over more than a decade, since the effective D of a 0-60 % layer is
      uncertain by a factor of several (the Stokes-Einstein D(w) of REFERENCES.md 2 falls
      ~60-fold from water to 60 %).
    - sigma0: uniform 0.2-8 mm: the mixing width is not measured.
    - h0: the interface marked with a ruler, +-2 mm.
    - w_bottom: syrup made up by weight, +-1 % (mass fraction 0.01).
    - laser_dz: laser height read off a ruler, +-0.5 mm.
    - s_extra_px: unmodelled centerline scatter, log-uniform.
    Bounds hold every prior's mass beyond 3 sd.
    """
    return {
        "parameters": {
            "D": {"prior": "loguniform", "lower": 1.5e-10, "upper": 2.0e-9, "scale": "log", "unit": "m^2/s"},
            "sigma0": {"prior": "uniform", "lower": 2.0e-4, "upper": 8.0e-3, "unit": "m"},
            "h0": {"prior": "normal", "mu": 0.031, "sigma": 0.002, "lower": 0.022, "upper": 0.040, "unit": "m"},
            "w_bottom": {"prior": "normal", "mu": 0.60, "sigma": 0.01, "lower": 0.56, "upper": 0.64, "unit": ""},
            "laser_dz": {"prior": "normal", "mu": 0.0, "sigma": 5.0e-4, "lower": -2.0e-3, "upper": 2.0e-3, "unit": "m"},
            "s_extra_px": {"prior": "loguniform", "lower": 0.01, "upper": 2.0, "scale": "log", "unit": "px"},
        },
        "times": [float(t) for t in spec["times_s"]],
        "likelihood": {"correlation": "ar1"},
        "optimizer": {"n_starts": 2, "maxeval": 1500, "seed": 0},
        # tau estimated from chains 50 steps apart fluctuates by a few % by itself, so a 1 % rule
        # stretches chains to ~150 tau; 5 % still requires 50 tau
        "sampler": {"max_steps": 2000, "check_every": 50, "target_tau": 50, "tau_rtol": 0.05, "seed": 0},
    }


def extract_section() -> dict:
    """The ``extract`` settings that work on these photos (no glass edges or markers are drawn).

    The straight-line rejector would take the nearly straight descending leg for a glass edge,
    and the displaced re-entry leg for a ghost of the faint direct reflection 15-20 px away.
    """
    return {"straight_line_min_length_px": 1.0e5, "ghost_max_distance_px": 8.0, "mask_markers": False}


def experiment_config(base: dict, spec: dict = SERIES) -> dict:
    """The experiment config the fit reads: the scene as measured (prior centres), not the truth."""
    c = copy.deepcopy(base)
    c["name"] = spec["name"]
    c["description"] = (f"Synthetic time series of the bouncing scene (laser 3.30 cm): {len(spec['times_s'])} photos "
                        f"at {', '.join(f'{t / DAY:g}' for t in spec['times_s'])} days; sigma0 unknown to the fit.")
    fs = fit_section(spec)
    p = fs["parameters"]
    c["medium"].update({"D": 4.6e-10, "sigma0": 0.002, "h0": p["h0"]["mu"], "w_bottom": p["w_bottom"]["mu"],
                        "time": float(spec["times_s"][0])})
    c["camera"] = {**c.get("camera", {}), **spec["camera"]}
    c["photo"] = {**c.get("photo", {}), "capture_time": capture_times(spec["start_time"], spec["times_s"][:1])[0]}
    c["extract"] = extract_section()
    c["fit"] = fs
    return c


def truth(base: dict, spec: dict = SERIES) -> dict:
    """The true parameters in the fit's names (nuisance offsets are zero by construction)."""
    t = {**spec["truth"], "laser_dz": 0.0}
    return {
        "experiment": spec["name"],
        "parameters": t,
        "units": {"D": "m^2/s", "sigma0": "m", "h0": "m", "w_bottom": "", "laser_dz": "m"},
        "times_s": [float(x) for x in spec["times_s"]],
        "start_time": spec["start_time"],
        "capture_times": capture_times(spec["start_time"], spec["times_s"]),
        "photos": [f"photo_{k}.jpg" for k in range(len(spec["times_s"]))],
        "base_config": str(BASE_CONFIG.relative_to(ROOT)),
        "note": "D t + sigma0^2/2 is what one photo constrains; the series separates D from sigma0.",
    }


def _dump_yaml(path: Path, data: dict, header: str) -> None:
    text = header + yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=110)
    # the result must read back through the project's loader and pass the schema
    with atomic_path(path) as tmp:
        tmp.write_text(text)
        parsed, root = read_yaml(tmp)
        validate(parsed, str(path), root)


def setup(outdir: str | Path, spec: dict = SERIES, base_config: str | Path = BASE_CONFIG) -> list[Path]:
    """Write ``experiment.yaml``, ``truth.json`` and ``photo_<k>.yaml`` into ``outdir``; return the paths."""
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    base, _ = read_yaml(base_config)
    written = []
    hdr = "# Generated by `snakemake --cores 2 synthetic` (pipeline/workflow/synthetic.py); do not edit by hand.\n"
    for k, c in enumerate(photo_configs(base, spec)):
        p = outdir / f"photo_{k}.yaml"
        _dump_yaml(p, c, hdr + f"# Scene of photo {k} at the TRUE profile (rendered by rrte simulate --photo).\n")
        written.append(p)
    p = outdir / "experiment.yaml"
    _dump_yaml(p, experiment_config(base, spec), hdr + "# The experiment as measured; the fit section's priors do not know the truth.\n")
    written.append(p)
    p = outdir / "truth.json"
    write_text(p, json.dumps(truth(base, spec), indent=2) + "\n")
    written.append(p)
    return written


def charuco(outdir: str | Path, n_views: int = 6, spec: dict = SERIES, seed: int = 5) -> list[Path]:
    """Synthetic ChArUco views (8-bit PNG) through the experiment's pinhole lens (no distortion)."""
    import cv2
    import numpy as np

    from ..measure.calibration import calibration_config, make_board
    from .synthetic_beam import charuco_views

    outdir = Path(outdir) / "calibration"
    outdir.mkdir(parents=True, exist_ok=True)
    cam = spec["camera"]
    W, H, f = int(cam["width"]), int(cam["height"]), float(cam["fx"])
    K = np.array([[f, 0.0, (W - 1) / 2], [0.0, f, (H - 1) / 2], [0.0, 0.0, 1.0]])
    board = make_board(calibration_config(None)["board"])
    images, _ = charuco_views(board, K, np.zeros(5), (W, H), n_views=n_views, seed=seed)
    paths = []
    for i, img in enumerate(images):
        p = outdir / f"view_{i}.png"
        with atomic_path(p) as tmp:  # the temporary name ends in .png, so cv2 picks the format
            if not cv2.imwrite(str(tmp), img):
                raise OSError(f"{p}: cannot write PNG")
        paths.append(p)
    return paths


def main(argv: list[str] | None = None) -> int:
    """``python -m pipeline.workflow.synthetic {setup,charuco} OUTDIR``."""
    from ..errors import RrteError

    ap = argparse.ArgumentParser(prog="python -m pipeline.workflow.synthetic", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("setup", help="experiment.yaml, truth.json and per-photo configs")
    s.add_argument("outdir")
    c = sub.add_parser("charuco", help="synthetic ChArUco calibration views")
    c.add_argument("outdir")
    c.add_argument("--views", type=int, default=6)
    args = ap.parse_args(argv)
    try:
        paths = setup(args.outdir) if args.cmd == "setup" else charuco(args.outdir, args.views)
    except RrteError as exc:
        print(f"pipeline.workflow.synthetic {args.cmd}: {exc}", file=sys.stderr)
        return exc.exit_code
    for p in paths:
        print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main())

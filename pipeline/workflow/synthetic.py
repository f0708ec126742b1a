"""Generate the committed synthetic experiments in ``data_synthetic/`` (the default workflow's data).

Photo-like time series of the paper's bouncing scene (laser 3.30 cm; Ament et al. 2014) at
three elapsed times, with a true initial mixing width sigma0 the fit does not know, so that D and
sigma0 are separable only through the time series (D t + sigma0^2/2 is all one photo sees;
DESIGN.md "Physics"). Each photo is rendered by ``rrte simulate --photo`` from a per-photo config
this module writes; the truth, the experiment config (with honest priors) and synthetic ChArUco
calibration views come from here too. Two series (:data:`EXPERIMENTS`, picked by the output
folder's name):

- ``lab_series`` (the workflow's default): what an experimenter has. The render's camera is turned
  a few degrees off the look-at pose (yaw, pitch, roll), off-centre, with a distorting lens (k1
  -0.08, k2 0.02) and an off-centre principal point; four ArUco markers are rendered on the front
  glass and ChArUco views through the same lens. The experiment config holds none of that camera:
  its intrinsics come from ``rrte calibrate`` of the views (``calibration/camera.yaml``), its pose
  from the markers (``camera.pose: markers``), its uncertainty into the posterior
  (``fit.camera_uncertainty``).
- ``bouncing_series``: the same physics seen by the exact, known camera (a self-consistency check
  of the forward model; not in the default workflow).

Subcommands (``python -m pipeline.workflow.synthetic SUB ...``), each one Snakemake job:

- ``setup OUTDIR``: ``experiment.yaml``, ``truth.json``, ``photo_<k>.yaml`` for every photo;
- ``charuco OUTDIR``: ``calibration/view_<i>.jpg`` ChArUco views through the render's lens (then
  ``rrte calibrate`` writes ``calibration/camera.yaml``, the Snakefile's ``synthetic_calibrate``).
"""

from __future__ import annotations

import argparse
import copy
import datetime as dt
import json
import math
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

#: ChArUco calibration views of every series: how many, and JPEG quality (a noisy 1280 x 800 grey
#: view is 570 kB as PNG, 125 kB as JPEG 85; the corners move by < 0.01 px)
N_VIEWS = 12
VIEW_QUALITY = 85

#: The experiment as a lab would have it: the camera is not known to the fit (see the module doc).
#: The render's camera: the look-at pose from 0.6 m, moved 8 mm right and 6 mm up, then turned
#: about its own centre by yaw 2.5, pitch -1.8, roll 1.2 degrees; a lens with k1 -0.08, k2 0.02
#: and the principal point 6 px right and 4 px up of the image centre.
LAB: dict[str, Any] = {
    **SERIES,
    "name": "lab_series",
    "times_s": [0.5 * DAY, 1.0 * DAY, 2.0 * DAY],
    "camera": {"width": 1280, "height": 800, "fx": 1600.0, "cx": 645.5, "cy": 395.5, "dist": [-0.08, 0.02, 0.0, 0.0, 0.0],
               "look_from": [0.208, -0.6, 0.046], "look_at": [0.208, 0.05, 0.046], "turn_deg": [2.5, -1.8, 1.2]},
    # four 20 mm markers on the outer face of the front glass, above the liquid (clear of the beam)
    "markers": {"dictionary": "DICT_4X4_50", "size": 0.02, "items": [
        {"id": 1, "center": [0.03, -0.005, 0.125]}, {"id": 2, "center": [0.37, -0.005, 0.125]},
        {"id": 3, "center": [0.03, -0.005, 0.097]}, {"id": 4, "center": [0.37, -0.005, 0.097]}]},
}

#: The series this module generates, by the name of their folder in data_synthetic/.
EXPERIMENTS: dict[str, dict] = {"lab_series": LAB, "bouncing_series": SERIES}


def render_camera(spec: dict) -> dict:
    """The render's ``camera`` section: the spec's intrinsics and, for a turned camera, the pose
    as ``rvec_tvec`` (the look-at pose turned about the camera centre by yaw about image y, pitch
    about image x, roll about the optical axis)."""
    cam = {k: v for k, v in spec["camera"].items() if k not in ("look_from", "look_at", "turn_deg")}
    if "turn_deg" not in spec["camera"]:
        return cam
    import cv2
    import numpy as np

    from ..optics.camera import look_at

    c = spec["camera"]
    R0 = look_at(c["look_from"], c["look_at"], fx=c["fx"], width=c["width"], height=c["height"]).R
    y, p, r = (math.radians(a) for a in c["turn_deg"])
    Ry = np.array([[math.cos(y), 0, math.sin(y)], [0, 1, 0], [-math.sin(y), 0, math.cos(y)]])
    Rx = np.array([[1, 0, 0], [0, math.cos(p), -math.sin(p)], [0, math.sin(p), math.cos(p)]])
    Rz = np.array([[math.cos(r), -math.sin(r), 0], [math.sin(r), math.cos(r), 0], [0, 0, 1]])
    R = Rz @ Rx @ Ry @ R0
    rvec = cv2.Rodrigues(R)[0].ravel()
    tvec = -R @ np.asarray(c["look_from"], float)
    return {**cam, "pose": "rvec_tvec", "rvec": [float(v) for v in rvec], "tvec": [float(v) for v in tvec]}


def known_camera(spec: dict) -> dict:
    """The experiment config's ``camera`` section: what the experimenter knows. With markers,
    only the image size, the calibration file and ``pose: markers``; else the exact camera."""
    if not spec.get("markers"):
        return render_camera(spec)
    return {"width": spec["camera"]["width"], "height": spec["camera"]["height"],
            "calibration_file": "calibration/camera.yaml", "pose": "markers", "marker_pose": "shared"}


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
        c["camera"] = {**c.get("camera", {}), **render_camera(spec)}
        if spec.get("markers"):
            c["markers"] = copy.deepcopy(spec["markers"])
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


def extract_section(spec: dict = SERIES) -> dict:
    """The ``extract`` settings that work on these photos (no glass edges are drawn).

    The straight-line rejector would take the nearly straight descending leg for a glass edge,
    and the displaced re-entry leg for a ghost of the faint direct reflection 15-20 px away.
    Markers, where rendered, are masked.
    """
    return {"straight_line_min_length_px": 1.0e5, "ghost_max_distance_px": 8.0, "mask_markers": bool(spec.get("markers"))}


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
    c["camera"] = known_camera(spec)
    c["photo"] = {**c.get("photo", {}), "capture_time": capture_times(spec["start_time"], spec["times_s"][:1])[0]}
    c["extract"] = extract_section(spec)
    if spec.get("markers"):
        c["description"] += " Camera: calibrated from ChArUco views, pose from the markers, its uncertainty in the posterior."
        c["markers"] = copy.deepcopy(spec["markers"])
        c["calibration"] = {"distortion_model": "auto"}
        fs["camera_uncertainty"] = True
        # the camera's nuisance parameters add ~10 dimensions: the local polish needs more steps
        # (1500 stopped it short, MAXEVAL_REACHED, and rrte sample refuses an unconverged fit)
        fs["optimizer"]["maxeval"] = 4000
        # 14 free parameters: tau ~ 47 steps, so 50 tau after burn-in needs ~2500 steps
        fs["sampler"]["max_steps"] = 3000
        # sigma_scale, estimated per photo, already scales the scatter: s_extra_px was unidentified
        # (on its lower bound, 0.01 px, in every fit of this series), and an unidentified parameter
        # against a bound is what an ensemble sampler mixes worst
        del fs["parameters"]["s_extra_px"]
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


def series_of(outdir: str | Path) -> dict:
    """The series of :data:`EXPERIMENTS` that ``outdir`` (named like it) holds."""
    name = Path(outdir).resolve().name
    if name not in EXPERIMENTS:
        from ..errors import InputError
        raise InputError(f"{outdir}: the folder's name must be one of the synthetic series {', '.join(EXPERIMENTS)}.")
    return EXPERIMENTS[name]


def setup(outdir: str | Path, spec: dict | None = None, base_config: str | Path = BASE_CONFIG) -> list[Path]:
    """Write ``experiment.yaml``, ``truth.json`` and ``photo_<k>.yaml`` into ``outdir``; return the paths."""
    outdir = Path(outdir)
    spec = spec or series_of(outdir)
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


def charuco(outdir: str | Path, spec: dict | None = None, seed: int = 5) -> list[Path]:
    """:data:`N_VIEWS` synthetic ChArUco views (8-bit JPEG) through the render's lens (the
    intrinsics and distortion of :func:`render_camera`), ``calibration/view_<i>.jpg``."""
    import cv2

    from ..measure.calibration import calibration_config, make_board
    from ..optics.camera import camera_from_config
    from .synthetic_beam import charuco_views

    spec = spec or series_of(outdir)
    outdir = Path(outdir) / "calibration"
    outdir.mkdir(parents=True, exist_ok=True)
    cam = camera_from_config(render_camera(spec))
    board = make_board(calibration_config(None)["board"])
    images, _ = charuco_views(board, cam.K, cam.dist, (cam.width, cam.height), n_views=N_VIEWS, seed=seed)
    paths = []
    for i, img in enumerate(images):
        p = outdir / f"view_{i}.jpg"
        with atomic_path(p) as tmp:  # the temporary name keeps the suffix, so cv2 picks the format
            if not cv2.imwrite(str(tmp), img, [int(cv2.IMWRITE_JPEG_QUALITY), VIEW_QUALITY]):
                raise OSError(f"{p}: cannot write JPEG")
        paths.append(p)
    return paths


def main(argv: list[str] | None = None) -> int:
    """``python -m pipeline.workflow.synthetic {setup,charuco} OUTDIR`` (OUTDIR named as a series)."""
    from ..errors import RrteError

    ap = argparse.ArgumentParser(prog="python -m pipeline.workflow.synthetic", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("setup", help="experiment.yaml, truth.json and per-photo configs")
    s.add_argument("outdir")
    c = sub.add_parser("charuco", help="synthetic ChArUco calibration views")
    c.add_argument("outdir")
    args = ap.parse_args(argv)
    try:
        paths = setup(args.outdir) if args.cmd == "setup" else charuco(args.outdir)
    except RrteError as exc:
        print(f"pipeline.workflow.synthetic {args.cmd}: {exc}", file=sys.stderr)
        return exc.exit_code
    for p in paths:
        print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main())

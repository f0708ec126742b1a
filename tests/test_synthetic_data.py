"""The committed synthetic experiments (data_synthetic/) are what pipeline/workflow/synthetic.py
makes now, and the default one gives the fit only what an experimenter knows."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from pipeline.config import load
from pipeline.measure.calibration import read_covariance
from pipeline.workflow import synthetic

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "data_synthetic"
#: what a camera section may say without knowing the render's camera
KNOWN_CAMERA_KEYS = {"width", "height", "calibration_file", "pose", "marker_pose"}


def test_committed_configs_are_what_the_generator_writes(tmp_path):
    for name in synthetic.EXPERIMENTS:
        out = tmp_path / name
        written = synthetic.setup(out)
        for p in written:
            assert (DATA / name / p.name).read_text() == p.read_text(), f"{name}/{p.name} is stale: snakemake synthetic"


def test_default_experiment_sees_only_calibration_and_markers():
    wf = yaml.safe_load((ROOT / "configs" / "workflow.yaml").read_text())
    default = wf["experiments"][0]
    assert default["name"] == "lab_series"
    d = ROOT / default["dir"]
    cfg = load(d / "experiment.yaml")
    cam = {k: v for k, v in yaml.safe_load((d / "experiment.yaml").read_text())["camera"].items()}
    assert set(cam) <= KNOWN_CAMERA_KEYS, sorted(set(cam) - KNOWN_CAMERA_KEYS)
    assert cam["pose"] == "markers" and cfg["fit"]["camera_uncertainty"] is True
    # the intrinsics are rrte calibrate's, with its covariance, from the committed views
    cal = Path(cfg["camera"]["calibration_file"])
    assert cal.is_file() and read_covariance(cal) is not None
    assert len(list((d / "calibration").glob("view_*.jpg"))) == synthetic.N_VIEWS
    # the render's camera (in the photos' configs) is turned and distorted, and none of its
    # numbers reach the experiment config
    raw = yaml.safe_load((d / "experiment.yaml").read_text())
    known = _numbers({k: v for k, v in raw.items() if k != "markers"})  # the markers are measured
    for k in range(len(default["photos"])):
        render = yaml.safe_load((d / f"photo_{k}.yaml").read_text())
        rc = render["camera"]
        assert rc["pose"] == "rvec_tvec" and rc["dist"][0] != 0
        for v in list(rc["rvec"]) + list(rc["tvec"]) + [rc["fx"], rc["cx"], rc["cy"]] + rc["dist"][:2]:
            assert not np.isclose(known, v, rtol=1e-9, atol=0).any(), v
        # the markers are where the experimenter measured them, the same as rendered
        assert render["markers"] == raw["markers"]
        assert (d / default["photos"][k]).is_file()
    assert np.isclose(raw["fit"]["times"], synthetic.LAB["times_s"]).all()


def _numbers(tree) -> np.ndarray:
    """Every number in a parsed YAML tree."""
    if isinstance(tree, dict):
        return np.concatenate([_numbers(v) for v in tree.values()] or [np.zeros(0)])
    if isinstance(tree, list):
        return np.concatenate([_numbers(v) for v in tree] or [np.zeros(0)])
    return np.array([float(tree)]) if isinstance(tree, (int, float)) and not isinstance(tree, bool) else np.zeros(0)

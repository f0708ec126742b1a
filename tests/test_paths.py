"""A file named in a config (camera.calibration_file) is found next to the config, whichever
directory a stage runs from."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline import config
from pipeline.infer.fit import build_problem, load_inference_config
from pipeline.infer.forward import build_forward_model
from pipeline.optics.camera import camera_from_config, look_at, write_camera_yaml

ROOT = Path(__file__).resolve().parent.parent
SERIES = ROOT / "data_synthetic" / "bouncing_series"
FX_FILE = 1603.25  # the calibration file's focal length (the config's own fx is 1600)


@pytest.fixture
def experiment(tmp_path):
    """exp/experiment.yaml naming ``cal/camera.yaml`` relatively, and another directory to run in."""
    exp = tmp_path / "exp"
    (exp / "cal").mkdir(parents=True)
    cfg = yaml.safe_load((SERIES / "experiment.yaml").read_text())
    cfg["camera"]["calibration_file"] = "cal/camera.yaml"
    cfg["fit"]["times"] = cfg["fit"]["times"][:1]  # one photo
    (exp / "experiment.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    write_camera_yaml(exp / "cal" / "camera.yaml", look_at([0, -1, 0], [0, 0, 0], fx=FX_FILE, width=1280, height=800))
    (exp / "photo_0.jpg").write_bytes((SERIES / "photo_0.jpg").read_bytes())
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    return exp, elsewhere


def test_resolve_paths_leaves_absolute_and_missing_keys_alone(tmp_path):
    cfg = {"camera": {"calibration_file": "/abs/cam.yaml"}, "tank": {}}
    assert config.resolve_paths(cfg, tmp_path / "c.yaml")["camera"]["calibration_file"] == "/abs/cam.yaml"
    assert config.resolve_paths({"tank": {}}, tmp_path / "c.yaml") == {"tank": {}}
    rel = config.resolve_paths({"camera": {"calibration_file": "a/b.yaml"}}, tmp_path / "sub" / "c.yaml")
    assert rel["camera"]["calibration_file"] == str((tmp_path / "sub" / "a" / "b.yaml").resolve())


def test_every_stage_reads_the_calibration_next_to_the_config(experiment, monkeypatch):
    exp, elsewhere = experiment
    monkeypatch.chdir(elsewhere)
    rel_config = os.path.relpath(exp / "experiment.yaml", elsewhere)
    # render, calibrate, trace and extract load with config.load; fit, sample and report with
    # load_inference_config; each builds its camera from the section without a base directory
    for cfg in (config.load(rel_config), load_inference_config(rel_config)[0]):
        assert Path(cfg["camera"]["calibration_file"]) == (exp / "cal" / "camera.yaml").resolve()
        assert camera_from_config(cfg["camera"]).K[0, 0] == FX_FILE
    assert build_forward_model(load_inference_config(rel_config)[0]).cam.K[0, 0] == FX_FILE
    # the real extract stage, as a separate process run from the other directory
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-m", "pipeline.cli", "extract", os.path.relpath(exp / "photo_0.jpg", elsewhere),
                        "-c", rel_config, "-o", "cl.csv"], capture_output=True, text=True, env=env, cwd=elsewhere)
    assert r.returncode == 0, r.stderr
    # the fit stage's inputs from the centerline just written: its forward model has the file's camera
    _, fs, _, like = build_problem(["cl.csv"], rel_config)
    assert like.forward.cam.K[0, 0] == FX_FILE
    assert np.isfinite(fs["times"][0])

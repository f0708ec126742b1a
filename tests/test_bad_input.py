"""Bad input of every kind, as a user gives it: the promised exit code and one line naming the file.

The probes are defined once, in pipeline.workflow.reliability (``rrte bench reliability`` counts the
same ones); each runs in-process through pipeline.cli.main on a small rendered experiment.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest
import yaml

from pipeline import config
from pipeline.errors import InputError
from pipeline.imageio import read_image
from pipeline.workflow import reliability as R

ROOT = Path(__file__).resolve().parent.parent
NAMES = [p.name for p in R.probes(Path("unused"))]


@pytest.fixture(scope="module")
def exp(tmp_path_factory):
    return R.experiment(tmp_path_factory.mktemp("probe_experiment"))


@pytest.mark.parametrize("name", NAMES)
def test_probe(exp, tmp_path, name):
    probe = {p.name: p for p in R.probes(exp)}[name]
    r = R.run_probe(probe, tmp_path)
    assert r["outcome"] == "clean", r
    assert r["exit_code"] == probe.exit_code and probe.names in r["message"]
    # a value is quoted with at most ~80 characters, whatever its size
    assert len(r["message"]) < 400, r["message"]


def test_every_issue_item_has_a_probe():
    wanted = {"config_nan_rtol", "config_nan_position", "config_duplicate_key", "config_alias_bomb", "config_huge",
              "config_5000_digit_integer", "image_96_MP_header", "image_over_pixel_limit", "image_all_black",
              "image_noise", "calibration_file_not_yaml", "sample_fit_is_a_directory", "sample_output_not_hdf5",
              "sample_chain_of_another_config", "sample_chain_being_written", "disk_full",
              "csv_of_another_experiment", "csv_of_another_config"}
    assert wanted <= set(NAMES)


def test_no_pillow_bomb_warning_before_the_size_check(tmp_path):
    big = tmp_path / "big.jpg"
    big.write_bytes(R._jpeg_claiming(12000, 8000))  # 96 MP: Pillow itself would warn (> 89 MP)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(InputError, match="big.jpg: image is 12000x8000 px but camera"):
            read_image(big, expect_size=(320, 200))
        with pytest.raises(InputError, match=r"big.jpg: image is 12000x8000 px \(96 MP\), more than the limit of 50 MP"):
            read_image(big, limit=50_000_000)


def test_pixel_limit_from_the_environment(tmp_path, monkeypatch):
    big = tmp_path / "big.jpg"
    big.write_bytes(R._jpeg_claiming(400, 300))
    monkeypatch.setenv("RRTE_MAX_PIXELS", "100000")
    with pytest.raises(InputError, match=r"more than the limit of 0.1 MP; set RRTE_MAX_PIXELS"):
        read_image(big)
    monkeypatch.setenv("RRTE_MAX_PIXELS", "lots")
    with pytest.raises(InputError, match="RRTE_MAX_PIXELS = 'lots' must be a positive number"):
        read_image(big)


def test_sidecar_records_the_experiment(exp):
    side = json.loads((exp / "c.json").read_text())
    cfg = config.load(exp / "exp.yaml")
    assert side["experiment"] == json.loads(json.dumps(config.experiment_record(cfg)))
    assert side["experiment"]["name"] == "probe_tank" and len(side["experiment"]["config_sha256"]) == 64
    # the record ignores the fit section: a new prior does not make the photo another experiment's
    cfg["fit"] = {"parameters": {}}
    assert config.experiment_record(cfg)["config_sha256"] == side["experiment"]["config_sha256"]


def test_snakemake_dry_run_refuses_a_nan_in_an_experiment_config(tmp_path):
    d = tmp_path / "exp"
    d.mkdir()
    text = (ROOT / "configs" / "bouncing_330.yaml").read_text().replace("D: 4.6e-10", "D: .nan")
    (d / "experiment.yaml").write_text(text)
    cfg = {"results": "res", "scenes": [], "sweeps": [],
           "experiments": [{"name": "nan_tank", "dir": str(d), "photos": ["p.jpg"]}]}
    cmd = [sys.executable, "-m", "snakemake", "-s", str(ROOT / "Snakefile"), "--directory", str(tmp_path),
           "--cores", "1", "--dry-run", "--config", *[f"{k}={json.dumps(v)}" for k, v in cfg.items()]]
    r = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=600)
    out = r.stdout + r.stderr
    assert r.returncode != 0 and "experiment.yaml:20: medium.D = nan is not a finite number" in out, out[-3000:]


def test_ctrl_c_in_the_sampler_workers_is_one_line(exp, tmp_path):
    # rrte sample with two worker processes, interrupted as a terminal (or Snakemake) does: SIGINT
    # to the whole process group; every process gets it, only one line may come out
    cmd = [sys.executable, "-m", "pipeline.cli", "sample", str(exp / "c.csv"), "-c", str(exp / "exp.yaml"),
           "--fit", str(exp / "fit.json"), "-o", str(tmp_path / "chain.h5"), "--workers", "2",
           "--max-steps", "100000", "--no-progress"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        deadline = time.monotonic() + 300
        while not (tmp_path / "chain.h5").exists() and p.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)  # the first checkpoint: the workers are busy with walkers
        assert (tmp_path / "chain.h5").exists(), p.communicate()
        os.killpg(p.pid, signal.SIGINT)
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 130, err
    assert "Traceback" not in err and err.strip().splitlines()[-1] == "rrte sample: interrupted.", err
    assert len([ln for ln in err.splitlines() if "KeyboardInterrupt" in ln or "interrupted" in ln]) == 1, err
    # and what was sampled before the interrupt is kept
    from pipeline.infer.chain import Chain
    cfg = yaml.safe_load((exp / "exp.yaml").read_text())
    assert Chain.open(tmp_path / "chain.h5", cfg["fit"]["sampler"]["nwalkers"], 3).iteration > 0


def test_posterior_summary_records_the_index_table(exp, tmp_path):
    # docs/formats.md: the summary names the n(w) table the forward model used (here the built-in)
    from pipeline import cli
    from pipeline.physics import index_table

    summary = tmp_path / "chain.json"
    rc = cli.main(["sample", str(exp / "c.csv"), "-c", str(exp / "exp.yaml"), "--fit", str(exp / "fit.json"),
                   "-o", str(tmp_path / "chain.h5"), "--summary", str(summary), "--max-steps", "20",
                   "--workers", "1", "--no-progress"])
    assert rc in (0, 1)  # 20 steps: capped, not converged
    assert json.loads(summary.read_text())["index_table"] == index_table.builtin().record()

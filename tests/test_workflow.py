"""The Snakefile, run for real (subprocess snakemake from this venv, in temporary folders):

- a two-point D sweep plus one deliberately bad point, with --keep-going, through the
  cluster-generic executor and a local submit script when that plugin is installed (else the
  local executor): the good points finish, the summary puts each recovered D beside its truth and
  marks the bad point failed;
- resuming: a removed output and an interrupted run recompute only what is missing, and an
  interrupted emcee chain is continued, not restarted.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent
SNAKEFILE = ROOT / "Snakefile"
HAVE_CLUSTER_GENERIC = importlib.util.find_spec("snakemake_executor_plugin_cluster_generic") is not None

SUBMIT = """#!/bin/bash
# a local stand-in for a batch system: run the job script in the background, print a job id
echo "$$ $(date +%s.%N) $1" >> "{log}"
nohup bash "$1" > "$1.out" 2>&1 &
echo $!
"""


#: a hang guard, not a speed test: generous enough for a slow, busy machine (speed is rrte bench's job)
HANG_GUARD_S = 1800.0


def snakemake(workdir: Path, *args: str, config: dict, timeout: float = HANG_GUARD_S, check: bool = False,
              background: bool = False):
    # Snakemake reads True/False as booleans, JSON's true/false as strings
    cfg = [f"{k}={v}" if isinstance(v, bool) else f"{k}={json.dumps(v)}" for k, v in config.items()]
    cmd = [sys.executable, "-m", "snakemake", "-s", str(SNAKEFILE), "--directory", str(workdir), *args, "--config", *cfg]
    env = {**os.environ}
    if background:
        return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
                                start_new_session=True)
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
    if check and r.returncode != 0:
        raise AssertionError(f"snakemake failed ({r.returncode}):\n{r.stdout[-3000:]}\n{r.stderr[-5000:]}")
    return r


#: what the tests run, smaller than the shipped sweep's fast settings (640 x 400, 16 sub-rays): a
#: quarter of the pixels and sub-rays still recover D to a few Laplace sd (2.2 sd at 3e-10, 2.1 sd
#: at 7e-10 when this was written), and every job costs seconds
TINY = {"camera.width": 320, "camera.height": 200, "camera.fx": 400.0, "render.sub_rays": 4}

#: the sweep fixture's D grid: the ends of the shipped d_three grid (3.0, 4.6, 7.0 x 1e-10). Two good
#: points, not three (issue 15: the fixture was a third of the suite's work; each point is six
#: submitted jobs, ~6 s CPU each, nearly all of it process start-up): two distinct truths still show
#: each recovered D beside its own truth, and D = 4.6e-10 is recovered at full size by test_chain.
GRID = [3.0e-10, 7.0e-10]
GOOD = ("p000", "p001")
#: the bad point, after the grid's points
BAD = "p002"


def make_sweep(folder: Path, name: str, bad_point: bool = True, **changes) -> Path:
    """The shipped d_three sweep at :data:`TINY` size, its base made absolute, plus (optionally) one
    point that cannot work."""
    s = yaml.safe_load((ROOT / "configs" / "sweeps" / "d_three.yaml").read_text())
    s["name"] = name
    s["base"] = str(ROOT / "configs" / "bouncing_330.yaml")
    if bad_point:
        # no beam can be 1e6 px long: extract exits 3 ("no laser beam found")
        s["points"] = [{"medium.D": 4.6e-10, "extract.min_length_px": 1.0e6}]
    s.update(changes)
    s["set"] = {**s["set"], **TINY}
    folder.mkdir(parents=True, exist_ok=True)
    p = folder / f"{name}.yaml"
    p.write_text(yaml.safe_dump(s, sort_keys=False))
    return p


def base_config(tmp: Path, sweep: str) -> dict:
    return {"results": "res", "scenes": [], "experiments": [], "sweeps": [sweep], "sweep_dir": str(tmp / "sweeps")}


@pytest.fixture(scope="module")
def sweep_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("wf")
    make_sweep(tmp / "sweeps", "t3", grid={"medium.D": GRID})
    cfg = {**base_config(tmp, "t3"), "guided": True}
    if HAVE_CLUSTER_GENERIC:
        log = tmp / "submitted.txt"
        submit = tmp / "submit.sh"
        submit.write_text(SUBMIT.format(log=log))
        submit.chmod(0o755)
        # a status check every second, not Snakemake's default 10 s: each stage of a point waits
        # for the check that sees its input finished, which was most of this fixture's time
        args = ["--executor", "cluster-generic", "--cluster-generic-submit-cmd", str(submit), "--jobs", "2",
                "--latency-wait", "5", "--seconds-between-status-checks", "1"]
    else:
        log, args = None, ["--cores", "2"]
    t0 = time.perf_counter()
    r = snakemake(tmp, *args, "--keep-going", config=cfg)
    return {"tmp": tmp, "cfg": cfg, "result": r, "submit_log": log, "seconds": time.perf_counter() - t0,
            "res": tmp / "res" / "sweeps" / "t3"}


def rows_of(path: Path) -> dict[str, dict]:
    return {r["point"]: r for r in csv.DictReader(path.open())}


def test_good_points_finish_bad_point_fails_and_is_marked(sweep_run):
    r, res = sweep_run["result"], sweep_run["res"]
    out = r.stdout + r.stderr
    assert r.returncode != 0, "the bad point must fail the run"
    assert "Error in rule sweep_extract" in out and BAD in out
    for p in GOOD:
        assert (res / p / "fit.json").is_file(), out[-4000:]
    assert not (res / BAD / "centerline.csv").exists() and (res / BAD / "photo.jpg").exists()
    rows = rows_of(res / "summary.csv")
    assert list(rows) == [*GOOD, BAD]
    assert [rows[p]["status"] for p in GOOD] == ["ok"] * len(GOOD)
    assert rows[BAD]["status"].startswith("failed at extract") and "no laser beam found" in rows[BAD]["status"]
    page = (res / "report.html").read_text()
    assert 'class="failed"' in page and page.count("data:image/png;base64,") >= 2


def test_summary_shows_recovered_D_beside_truth(sweep_run):
    rows = rows_of(sweep_run["res"] / "summary.csv")
    for p, truth in zip(GOOD, GRID, strict=True):
        r = rows[p]
        assert float(r["medium.D"]) == truth and float(r["D_true"]) == truth
        D, sd = float(r["D_fit"]), float(r["D_fit_sd"])
        # the MAP within 5 of its own Laplace standard deviations of the truth (these renders
        # have no model error beyond the extractor's; a bias above that is a finding, not noise)
        assert abs(D - truth) < 5 * sd, (p, D, truth, sd)
        assert r["fit_converged"] == "true"
        for stage in ("simulate", "extract", "fit"):
            assert float(r[f"time_{stage}_s"]) > 0  # from the Snakemake benchmark files


@pytest.mark.skipif(not HAVE_CLUSTER_GENERIC, reason="snakemake-executor-plugin-cluster-generic is not installed")
def test_jobs_ran_as_independent_submitted_scripts(sweep_run):
    lines = sweep_run["submit_log"].read_text().splitlines()
    # one submission per job: 3 configs, 3 renders, 3 extractions, 2 fits (the bad point stops at
    # extract), 2 guided extractions and 2 guided fits
    assert len(lines) == 3 * 3 + 3 * 2, lines
    scripts = [ln.split()[2] for ln in lines]
    assert len(set(scripts)) == len(scripts)  # every job its own script, own process, sharing only files


def test_removed_output_recomputes_only_its_stage(sweep_run):
    tmp, cfg, res = sweep_run["tmp"], sweep_run["cfg"], sweep_run["res"]
    keep = {p: {f: (res / p / f).stat().st_mtime_ns for f in ("config.yaml", "photo.jpg", "centerline.csv")}
            for p in GOOD}
    fit0 = (res / "p000" / "fit.json").stat().st_mtime_ns
    (res / "p001" / "fit.json").unlink()
    r = snakemake(tmp, "--cores", "2", "--dry-run", config=cfg, check=True)
    dry = r.stdout + r.stderr
    planned = {ln.split(":", 1)[1].strip() for ln in dry.splitlines() if ln.strip().startswith("output:")}
    planned = {q.strip() for s in planned for q in s.split(",")}
    assert "res/sweeps/t3/p001/fit.json" in planned
    assert not any("/p000/" in q for q in planned), planned  # the other good point: nothing
    assert not any(q.endswith(("photo.jpg", "centerline.csv", "config.yaml")) and "/p001/" in q for q in planned), planned
    r = snakemake(tmp, "--cores", "2", "--keep-going", config=cfg)
    assert (res / "p001" / "fit.json").is_file(), r.stdout[-3000:]
    for p, files in keep.items():
        for f, m in files.items():
            assert (res / p / f).stat().st_mtime_ns == m, (p, f)
    assert (res / "p000" / "fit.json").stat().st_mtime_ns == fit0


def test_interrupted_run_resumes_without_recomputing(sweep_run):
    tmp, cfg, res = sweep_run["tmp"], sweep_run["cfg"], sweep_run["res"]
    p = GOOD[-1]
    (res / p / "fit.json").unlink()
    log = res / p / "logs" / "fit.log"
    log.unlink()
    photo = (res / p / "photo.jpg").stat().st_mtime_ns
    proc = snakemake(tmp, "--cores", "1", "--keep-going", config=cfg, background=True)
    t0 = time.time()
    # the fit job has started once its shell opened the log; interrupt the run right then
    while not log.exists():
        assert proc.poll() is None and time.time() - t0 < HANG_GUARD_S, "the fit job never started"
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGTERM)
    proc.wait(timeout=HANG_GUARD_S)
    assert not (res / p / "fit.json").exists()  # nothing half-written
    assert not list((res / p).glob(".fit.json*"))
    r = snakemake(tmp, "--cores", "2", "--dry-run", "--rerun-incomplete", config=cfg, check=True)
    dry = r.stdout + r.stderr
    planned = [q.strip() for ln in dry.splitlines() if ln.strip().startswith("output:") for q in ln.split(":", 1)[1].split(",")]
    assert any(q == f"res/sweeps/t3/{p}/fit.json" for q in planned), dry[-3000:]
    # the bad point is retried (its extraction never finished); nothing finished is redone
    assert not any(q.endswith(("photo.jpg", "render.exr", "centerline.csv", "config.yaml")) and f"/{BAD}/" not in q
                   for q in planned), planned
    snakemake(tmp, "--cores", "2", "--keep-going", "--rerun-incomplete", config=cfg)
    assert (res / p / "fit.json").is_file()
    assert (res / p / "photo.jpg").stat().st_mtime_ns == photo


def test_interrupted_chain_is_continued(tmp_path):
    # one point sampled with a tiny chain; a partial chain left by a killed job sits at the
    # workflow's chain path: the rerun must continue it (same first steps), not start over
    fit = yaml.safe_load((ROOT / "configs" / "sweeps" / "d_three.yaml").read_text())["set"]["fit"]
    fit["sampler"] = {"nwalkers": 4, "max_steps": 40, "check_every": 20, "target_tau": 50, "seed": 1}
    make_sweep(tmp_path / "sweeps", "t1", bad_point=False, grid={"medium.D": [4.6e-10]}, stages="sample",
               set={**yaml.safe_load((ROOT / "configs" / "sweeps" / "d_three.yaml").read_text())["set"], "fit": fit})
    cfg = {**base_config(tmp_path, "t1"), "guided": True}
    res = tmp_path / "res" / "sweeps" / "t1" / "p000"
    # (with guided: true, the default, the workflow samples the guided centerline from the guided fit)
    snakemake(tmp_path, "--cores", "2", "res/sweeps/t1/p000/fit_guided.json", config=cfg, check=True)
    # the partial chain a killed `rrte sample` leaves behind (20 of 40 steps)
    chain = res / "chain" / "posterior.h5"
    chain.parent.mkdir()
    env = {**os.environ}
    subprocess.run(["rrte", "sample", str(res / "centerline_guided.csv"), "-c", str(res / "config.yaml"), "--fit",
                    str(res / "fit_guided.json"), "-o", str(chain), "--summary", str(tmp_path / "partial.json"),
                    "--max-steps", "20", "--workers", "1", "--no-progress"], env=env, capture_output=True, text=True)
    with h5py.File(chain, "r") as f:
        first = np.array(f["mcmc"]["chain"][:20])
    r = snakemake(tmp_path, "--cores", "2", config=cfg)
    summ = json.loads((res / "posterior.json").read_text())
    assert summ["resumed"] is True and summ["n_steps"] == 40, (summ, r.stdout[-2000:])
    assert not chain.exists()  # moved onto the declared output ...
    assert (tmp_path / summ["backend"]).resolve() == (res / "posterior.h5").resolve()  # ... and the summary says so
    with h5py.File(res / "posterior.h5", "r") as f:
        assert np.array_equal(np.array(f["mcmc"]["chain"][:20]), first)
    rows = rows_of(tmp_path / "res" / "sweeps" / "t1" / "summary.csv")
    lo, hi = float(rows["p000"]["D_ci95_lo"]), float(rows["p000"]["D_ci95_hi"])
    assert lo < float(rows["p000"]["D_median"]) < hi and rows["p000"]["D_in_ci95"] in ("true", "false")


def test_guided_round_ran_on_every_good_point_and_is_summarised(sweep_run):
    # the extract <-> fit iteration (guided: true): each point extracted again with its fit's MAP
    # curve as guide; the second fit is a byte copy of the first exactly when the guided
    # centerline equals the unguided one; the summary reports the second fit
    from pipeline.workflow.guided import same_centerlines
    res = sweep_run["res"]
    rows = rows_of(res / "summary.csv")
    for p in GOOD:
        d = res / p
        info = json.loads((d / "centerline_guided.json").read_text())["info"]
        assert info["guide"] == "fit MAP", info
        assert isinstance(info["guide_rejected_points"], int) and isinstance(info["guide_rejected_segments"], int)
        assert info["guide_rejected_points"] >= info["guide_rejected_segments"] >= 0
        same = same_centerlines([d / "centerline_guided.csv"], [d / "centerline.csv"])
        copied = (d / "fit_guided.json").read_bytes() == (d / "fit.json").read_bytes()
        log = (d / "logs" / "fit_guided.log").read_text()
        assert copied == same and ("no second fit" in log) == same, (p, same, log[-500:])
        fit = json.loads((d / "fit_guided.json").read_text())
        assert float(rows[p]["D_fit"]) == pytest.approx(fit["estimates"]["D"], rel=1e-5)
        first = json.loads((d / "fit.json").read_text())
        assert float(rows[p]["D_fit_unguided"]) == pytest.approx(first["estimates"]["D"], rel=1e-5)
        assert float(rows[p]["time_extract_guided_s"]) > 0 and float(rows[p]["time_fit_guided_s"]) > 0
    assert not (res / BAD / "centerline_guided.csv").exists()


def test_guided_fit_refits_a_changed_centerline(sweep_run, tmp_path):
    # a guided centerline that differs from the unguided one (here: its last 40 rows cut, as a
    # rejected end segment would) is fitted again, not copied
    from pipeline.workflow import guided
    d = sweep_run["res"] / "p000"
    lines = (d / "centerline.csv").read_text().splitlines(keepends=True)
    cut = tmp_path / "centerline_guided.csv"
    cut.write_text("".join(lines[:-40]))
    (tmp_path / "centerline_guided.json").write_bytes((d / "centerline.json").read_bytes())
    out = tmp_path / "fit_guided.json"
    rc = guided.guided_fit([cut], [d / "centerline.csv"], d / "fit.json", d / "config.yaml", out)
    fit = json.loads(out.read_text())
    assert rc == 0 and fit["converged"] and fit["extra"]["inputs"] == [str(cut)]
    assert out.read_bytes() != (d / "fit.json").read_bytes()
    assert not guided.same_centerlines([cut], [d / "centerline.csv"])


def _planned_commands(r) -> list[str]:
    return [ln.strip() for ln in (r.stdout + r.stderr).splitlines()
            if " rrte sample " in f" {ln.strip()}" or " rrte report " in f" {ln.strip()}"]


def test_sample_and_report_use_the_guided_outputs(sweep_run, tmp_path):
    # what `snakemake -n -p` would run: with guided on, rrte sample (sweep points and experiments)
    # and rrte report read the guided centerlines and the guided fit; with it off, the first ones
    tmp, cfg = sweep_run["tmp"], sweep_run["cfg"]
    r = snakemake(tmp, "--cores", "1", "--dry-run", "-p", "res/sweeps/t3/p000/posterior.json", config=cfg, check=True)
    cmd = [c for c in _planned_commands(r) if "rrte sample" in c]
    assert len(cmd) == 1 and "res/sweeps/t3/p000/centerline_guided.csv -c" in cmd[0], cmd
    assert "--fit res/sweeps/t3/p000/fit_guided.json" in cmd[0]
    exp = {"results": "res", "scenes": [], "sweeps": [], "experiments": [
        {"name": "lab", "dir": str(ROOT / "data_synthetic" / "lab_series"), "photos": ["photo_0.jpg", "photo_1.jpg"]}]}
    for on in (True, False):
        r = snakemake(tmp_path, "--cores", "1", "--dry-run", "-p", config={**exp, "guided": on}, check=True)
        cmds = _planned_commands(r)
        assert len(cmds) == 2, cmds
        folder, fit = ("centerlines_guided", "fit_guided.json") if on else ("centerlines", "fit.json")
        for c in cmds:
            assert f"res/lab/{folder}/photo_0.csv res/lab/{folder}/photo_1.csv" in c and f"--fit res/lab/{fit}" in c, c
        out = r.stdout + r.stderr
        assert ("rule extract_guided:" in out) == on and ("rule fit_guided:" in out) == on


def test_bad_workflow_config_is_refused_at_start_up(tmp_path):
    r = snakemake(tmp_path, "--cores", "1", "--dry-run", config={"results": "res", "scenes": ["no_such_scene"], "experiments": []})
    assert r.returncode != 0 and "configs/no_such_scene.yaml: config file not found" in r.stdout + r.stderr
    r = snakemake(tmp_path, "--cores", "1", "--dry-run", config={"results": "res", "sampel": {}})
    assert r.returncode != 0 and "sampel" in r.stdout + r.stderr
    (tmp_path / "sweeps").mkdir()
    (tmp_path / "sweeps" / "bad.yaml").write_text(f"base: {ROOT / 'configs' / 'bouncing_330.yaml'}\ngrid:\n  medium.Dx: [1.0e-10]\n")
    r = snakemake(tmp_path, "--cores", "1", "--dry-run", config={**base_config(tmp_path, "bad")})
    assert r.returncode != 0 and "unknown key 'Dx' in medium" in r.stdout + r.stderr

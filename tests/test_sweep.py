"""Tests of pipeline.workflow.sweep: expansion of sweep files into validated per-point configs, dotted keys,
clear errors, and the summary from a sweep's result files (no Snakemake run here; the workflow
tests run real sweeps)."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.config import load, read_yaml
from pipeline.errors import InputError
from pipeline.workflow import sweep as sw

ROOT = Path(__file__).resolve().parent.parent
BASE = ROOT / "configs" / "bouncing_330.yaml"


def write_sweep(tmp_path: Path, body: dict, name: str = "s") -> Path:
    body = {"base": str(BASE), **body}
    p = tmp_path / f"{name}.yaml"
    p.write_text(yaml.safe_dump(body, sort_keys=False))  # key order is the grid's axis order
    return p


FIT = {"parameters": {"D": {"prior": "loguniform", "lower": 1.0e-10, "upper": 2.0e-9, "scale": "log", "unit": "m^2/s"}}}


def test_parse_key_with_indices():
    assert sw.parse_key("medium.D") == ["medium", "D"]
    assert sw.parse_key("laser.position[2]") == ["laser", "position", 2]
    assert sw.parse_key("a.b[1][0].c") == ["a", "b", 1, 0, "c"]
    for bad in ("", "medium..D", "laser.position[x]", "1abc", "medium.D[]"):
        with pytest.raises(InputError, match="sweep key"):
            sw.parse_key(bad)


def test_grid_is_the_cartesian_product_in_order(tmp_path):
    p = write_sweep(tmp_path, {"set": {"fit": FIT}, "grid": {"medium.D": [3e-10, 5e-10], "laser.position[2]": [0.031, 0.033, 0.035]}})
    s = sw.load_sweep(p)
    assert list(s.points) == [f"p{i:03d}" for i in range(6)]
    # itertools.product order: the first key varies slowest
    assert [v["medium.D"] for v in s.points.values()] == [3e-10] * 3 + [5e-10] * 3
    assert [v["laser.position[2]"] for v in s.points.values()] == [0.031, 0.033, 0.035] * 2
    base, _ = read_yaml(BASE)
    for point, vals in s.points.items():
        c = s.configs[point]
        assert c["medium"]["D"] == vals["medium.D"]
        # a list index changes one element and leaves the others as in the base config
        assert c["laser"]["position"] == base["laser"]["position"][:2] + [vals["laser.position[2]"]]
        assert c["tank"] == base["tank"]
        assert c["name"] == f"s_{point}"
    assert s.swept_keys == ["medium.D", "laser.position[2]"]


def test_index_into_a_list_left_to_the_schema_default(tmp_path):
    # camera.position is not in the base config: the schema default list is indexed
    p = write_sweep(tmp_path, {"set": {"fit": FIT}, "grid": {"camera.position[1]": [-0.5, -0.7]}, "points": [{"photo.read_noise": 9.0}]})
    s = sw.load_sweep(p)
    default = sw.schema()["properties"]["camera"]["properties"]["position"]["default"]
    assert s.configs["p000"]["camera"]["position"] == [default[0], -0.5, default[2]]
    assert s.configs["p001"]["camera"]["position"] == [default[0], -0.7, default[2]]
    # explicit points come after the grid; a point without the grid key keeps the base value
    assert s.configs["p002"]["photo"]["read_noise"] == 9.0 and "camera" not in s.configs["p002"]


def test_random_draws_follow_their_distributions_and_seed(tmp_path):
    body = {"set": {"fit": FIT}, "random": {"n": 200, "seed": 3, "keys": {
        "medium.D": {"dist": "loguniform", "low": 2e-10, "high": 8e-10},
        "laser.position[2]": {"dist": "uniform", "low": 0.030, "high": 0.036},
        "photo.seed": {"dist": "integer", "low": 1, "high": 4},
        "medium.model": {"dist": "choice", "values": ["series", "erf"]}}}}
    a = sw.load_sweep(write_sweep(tmp_path, body, "a"))
    b = sw.load_sweep(write_sweep(tmp_path, body, "b"))
    assert [v for v in a.points.values()] == [v for v in b.points.values()]  # same seed, same draws
    D = np.array([v["medium.D"] for v in a.points.values()])
    z = np.array([v["laser.position[2]"] for v in a.points.values()])
    assert D.min() >= 2e-10 and D.max() <= 8e-10 and z.min() >= 0.030 and z.max() <= 0.036
    # log D is uniform: its mean is the log midpoint within 4 standard errors (sd of U(0,1) * width / sqrt n)
    lo, hi = math.log(2e-10), math.log(8e-10)
    assert abs(np.log(D).mean() - 0.5 * (lo + hi)) < 4 * (hi - lo) / math.sqrt(12 * len(D))
    assert abs(z.mean() - 0.033) < 4 * 0.006 / math.sqrt(12 * len(z))
    assert set(v["photo.seed"] for v in a.points.values()) == {1, 2, 3, 4}
    assert set(v["medium.model"] for v in a.points.values()) == {"series", "erf"}
    c = dict(body)
    c["random"] = {**body["random"], "seed": 4}
    other = sw.load_sweep(write_sweep(tmp_path, c, "c"))
    assert [v["medium.D"] for v in other.points.values()] != list(D)


def test_random_crossed_with_grid(tmp_path):
    p = write_sweep(tmp_path, {"set": {"fit": FIT}, "grid": {"medium.D": [3e-10, 5e-10]},
                               "random": {"n": 3, "keys": {"photo.read_noise": {"dist": "normal", "mu": 4.0, "sigma": 0.5}}}})
    s = sw.load_sweep(p)
    assert len(s.points) == 6
    noises = [v["photo.read_noise"] for v in s.points.values()]
    assert noises[:3] == noises[3:]  # the same draws under each grid value


@pytest.mark.parametrize("body, match", [
    ({"grid": {"medium.Dx": [1e-10]}}, r"s.yaml: point p000: sweep key 'medium.Dx': unknown key 'Dx' in medium; allowed keys are D, .*w_top"),
    ({"grid": {"lasr.position[2]": [0.03]}}, r"unknown key 'lasr' in \(top level\)"),
    ({"grid": {"laser.position[3]": [0.03]}}, r"sweep key 'laser.position\[3\]': index \[3\] is out of range; laser.position has 3 items"),
    ({"grid": {"medium.D[0]": [1e-10]}}, r"medium.D is not a list"),
    ({"grid": {"medium.D": [-1e-10]}}, r"s.yaml \(point p000\).*medium.D = -1e-10 is out of range.*\[point p000: medium.D = -1e-10\]"),
    ({"grid": {"medium.D": "4e-10"}}, r"s.yaml: grid.medium.D: 4e-10 is not of type 'array'"),
    ({"grid": {"medium.D": [4e-10]}, "stages": "render"}, r"stages: 'render' is not one of"),
    ({"grid": {"medium.D": [4e-10]}, "colour": 1}, r"unknown key 'colour' in \(top level\)"),
    ({"set": {"fit": FIT}}, r"needs at least one of grid, random or points"),
    ({"random": {"n": 2, "keys": {"medium.D": {"dist": "loguniform", "low": 0.0, "high": 1e-9}}}}, r"loguniform needs low > 0"),
    ({"random": {"n": 2, "keys": {"medium.D": {"dist": "normal", "mu": 4e-10}}}}, r"dist normal needs 'sigma'"),
])
def test_bad_sweeps_fail_with_one_clear_sentence(tmp_path, body, match):
    body = {"set": {"fit": FIT}, **body} if "set" not in body else body
    with pytest.raises(InputError, match=match):
        sw.load_sweep(write_sweep(tmp_path, body))


def test_missing_base_and_fit(tmp_path):
    p = tmp_path / "s.yaml"
    p.write_text(yaml.safe_dump({"base": "nope.yaml", "grid": {"medium.D": [1e-10]}}))
    with pytest.raises(InputError, match=r"base config nope.yaml not found"):
        sw.load_sweep(p)
    with pytest.raises(InputError, match=r"point p000 has no fit section"):
        sw.load_sweep(write_sweep(tmp_path, {"grid": {"medium.D": [1e-10]}}))


def test_point_config_is_written_atomically_and_reads_back(tmp_path):
    s = sw.load_sweep(write_sweep(tmp_path, {"set": {"fit": FIT}, "grid": {"medium.D": [3e-10, 7e-10]}}))
    out = tmp_path / "p001" / "config.yaml"
    out.parent.mkdir()
    sw.write_point_config(s, "p001", out)
    cfg = load(out)  # the CLI's loader: schema + physical checks
    assert cfg["medium"]["D"] == 7e-10 and cfg["fit"]["parameters"]["D"]["upper"] == 2e-9
    assert out.read_text().startswith("# sweep s, point p001: medium.D = 7e-10")
    assert [f.name for f in out.parent.iterdir()] == ["config.yaml"]  # no temporary left
    with pytest.raises(InputError, match="no point 'p009'"):
        sw.write_point_config(s, "p009", tmp_path / "x.yaml")


def test_shipped_sweeps_expand():
    for p in sorted((ROOT / "configs" / "sweeps").glob("*.yaml")):
        s = sw.load_sweep(p)
        assert s.name == p.stem and s.points
    s = sw.load_sweep(ROOT / "configs" / "sweeps" / "d_three.yaml")
    assert [v["medium.D"] for v in s.points.values()] == [3.0e-10, 4.6e-10, 7.0e-10]


def test_summary_from_result_files(tmp_path):
    # result files as the stages write them (fit.json, posterior.json, Snakemake benchmark TSVs);
    # the summary must put each recovered value beside the truth of its own point
    s = sw.load_sweep(write_sweep(tmp_path, {"set": {"fit": FIT}, "grid": {"medium.D": [3e-10, 5e-10, 7e-10]}, "stages": "sample"}))
    res = tmp_path / "res"
    est = {"p000": 3.3e-10, "p001": 4.9e-10}
    for point, D in est.items():
        d = res / point
        (d / "benchmarks").mkdir(parents=True)
        (d / "logs").mkdir()
        for stage, fname in sw.stage_files(s):
            (d / fname).write_text("x")
            (d / "benchmarks" / f"{stage}.tsv").write_text("s\th:m:s\tmax_rss\n2.5\t0:00:02\t100\n")
        (d / "fit.json").write_text(json.dumps({"estimates": {"D": D}, "laplace_sd": {"D": 0.1}, "converged": True}))
        (d / "posterior.json").write_text(json.dumps({"converged": True, "parameters": {
            "D": {"median": D, "ci68": [0.95 * D, 1.05 * D], "ci95": [0.85 * D, 1.15 * D]}}}))
    # p002 failed at extract: image and log exist, no centerline
    d = res / "p002"
    (d / "logs").mkdir(parents=True)
    (d / "photo.jpg").write_text("x")
    (d / "logs" / "extract.log").write_text("rrte extract: photo.jpg: no laser beam found (no ridge).\n")
    c, h = sw.summarise(s, res)
    rows = list(csv.DictReader(c.open()))
    assert [r["point"] for r in rows] == ["p000", "p001", "p002"]
    assert [r["status"] for r in rows[:2]] == ["ok", "ok"]
    assert rows[2]["status"].startswith("failed at extract: rrte extract: photo.jpg: no laser beam found")
    assert [float(r["D_true"]) for r in rows] == [3e-10, 5e-10, 7e-10]
    assert float(rows[0]["D_fit"]) == 3.3e-10 and rows[2]["D_fit"] == ""
    assert math.isclose(float(rows[0]["D_rel_err"]), 0.1, rel_tol=1e-9)
    # laplace_sd 0.1 in ln D -> 0.1 D
    assert math.isclose(float(rows[1]["D_fit_sd"]), 0.049e-9, rel_tol=1e-9)
    # truth 3e-10 against 3.3e-10 x [0.95, 1.05] (68 %) and x [0.85, 1.15] (95 %): outside, inside
    assert rows[0]["D_in_ci95"] == "true" and rows[0]["D_in_ci68"] == "false"
    assert rows[1]["D_in_ci68"] == "true"
    assert float(rows[0]["time_fit_s"]) == 2.5
    page = h.read_text()
    assert "Interval coverage" in page and "1/2 = 0.50" in page and "2/2 = 1.00" in page
    assert page.count("data:image/png;base64,") == 2 and 'class="failed"' in page

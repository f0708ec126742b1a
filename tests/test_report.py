"""Tests of the beam-fit report (``rrte report``, pipeline/workflow/report.py).

Real inputs, built quickly: two renders of the paper's bouncing scene (320x200 px, 4 sub-rays)
at two diffusion times; centerlines from the forward model at the truth plus Gaussian noise of
known sigma (extraction on images this small is unreliable, so the CSVs are synthetic, written
with ``pipeline.infer.fit.write_centerline_csv``); a MAP fit of D and h0 with NLopt; a short emcee run.
The HTML is parsed with ``html.parser`` for the elements the report promises.
"""

from __future__ import annotations

import base64
import copy
import hashlib
import json
import math
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline import __version__, cli, imageio
from pipeline import config as cfgmod
from pipeline.errors import InputError
from pipeline.infer.fit import build_problem, fit_map, write_centerline_csv
from pipeline.infer.forward import build_forward_model
from pipeline.infer.likelihood import LogPosterior
from pipeline.infer.sample import sample_posterior
from pipeline.render import render
from pipeline.workflow import report

ROOT = Path(__file__).resolve().parent.parent
TIMES = [43200.0, 86400.0]
SIGMA_PX = 0.3
TRUE_D, TRUE_H0 = 4.6e-10, 0.03  # configs/bouncing_330.yaml


# ----------------------------------------------------------------------------- HTML parsing
class _Dom(HTMLParser):
    """Flat list of elements with their attributes, classes and text (enough for these checks)."""

    VOID = {"img", "br", "meta", "link", "hr", "input"}

    def __init__(self) -> None:
        super().__init__()
        self.elements: list[dict] = []
        self.stack: list[dict] = []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        el = {"tag": tag, "attrs": a, "id": a.get("id"), "cls": set((a.get("class") or "").split()), "text": "",
              "parents": [p["id"] for p in self.stack if p["id"]], "pcls": set().union(*[p["cls"] for p in self.stack])}
        self.elements.append(el)
        if tag not in self.VOID:
            self.stack.append(el)

    def handle_endtag(self, tag):
        for i in range(len(self.stack) - 1, -1, -1):
            if self.stack[i]["tag"] == tag:
                del self.stack[i:]
                break
        for el in self.stack:  # cells and rows end words, as a browser's text would
            el["text"] += " "

    def handle_data(self, data):
        for el in self.stack:
            el["text"] += data

    def by_id(self, id_: str) -> dict:
        hits = [e for e in self.elements if e["id"] == id_]
        assert len(hits) == 1, f"expected one element #{id_}, found {len(hits)}"
        return hits[0]

    def by_class(self, cls: str) -> list[dict]:
        return [e for e in self.elements if cls in e["cls"]]

    def inside(self, id_: str, tag: str | None = None) -> list[dict]:
        return [e for e in self.elements if id_ in e["parents"] and (tag is None or e["tag"] == tag)]


def parse(html: str) -> _Dom:
    d = _Dom()
    d.feed(html)
    return d


def is_png(src: str) -> bool:
    assert src.startswith("data:image/png;base64,"), src[:40]
    return base64.b64decode(src.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"


# ----------------------------------------------------------------------------- inputs
@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    raw = yaml.safe_load((ROOT / "configs" / "bouncing_330.yaml").read_text())
    raw["camera"] = {"width": 320, "height": 200, "fx": 375.0}  # the default camera / 4
    # 4 laser sub-rays, and 4 in the report's reproduction renders below (its default 16): the
    # sub-rays make only the images shown; every number asserted here comes from the synthetic
    # centerlines, the fit, the chain or the renders' ground truth (the central laser ray traced
    # and projected, pipeline.render.truth.ground_truth), none of which depends on them. The four
    # renders were 59 s of the 100 s this file took under cProfile with 16 (load ~4.4).
    raw["render"] = {"sub_rays": 4}
    raw["fit"] = {"parameters": {"D": {"lower": 1e-10, "upper": 1.5e-9, "prior": "loguniform", "scale": "log"},
                                 "h0": {"lower": 0.02, "upper": 0.04}},
                  "times": TIMES, "likelihood": {"correlation": "none", "sigma_scale": 1.0}}
    cfgp = out / "exp.yaml"
    cfgp.write_text(yaml.safe_dump(raw))
    cfg = cfgmod.load(cfgp)
    images, csvs = [], []
    for k, t in enumerate(TIMES):
        c = copy.deepcopy(cfg)
        c["medium"]["time"] = t
        r = render.render(c, progress=False)
        p = out / f"photo{k}.exr"
        imageio.write_exr(p, {"R": r["rgb"][..., 0], "G": r["rgb"][..., 1], "B": r["rgb"][..., 2]},
                          {"config": json.dumps(c), "truth": json.dumps(r["truth"]), "software": f"rrte {__version__}"})
        images.append(p)
    fc = copy.deepcopy(cfg)
    fc["fit"] = raw["fit"]
    fm = build_forward_model(fc)
    rng = np.random.default_rng(1)
    for k in range(len(TIMES)):
        # every 3rd model point (~1.9 px apart) so that independent noise is the right model
        obs = fm({}, k)[::3] + rng.normal(0.0, SIGMA_PX, (len(fm({}, k)[::3]), 2))
        s = np.r_[0.0, np.cumsum(np.hypot(*np.diff(obs, axis=0).T))]
        n = len(s)
        p = out / f"cl{k}.csv"
        write_centerline_csv(p, {"s_px": s, "x_px": obs[:, 0], "y_px": obs[:, 1], "x_undist_px": obs[:, 0],
                                 "y_undist_px": obs[:, 1], "sx_px": np.full(n, SIGMA_PX), "sy_px": np.full(n, SIGMA_PX),
                                 "width_px": np.full(n, 2.0), "intensity": np.ones(n), "flags": np.zeros(n, int)})
        # the sidecar in rrte extract's format, with one rejected candidate
        (out / f"cl{k}.json").write_text(json.dumps({
            "input": str(images[k]), "input_sha256": hashlib.sha256(images[k].read_bytes()).hexdigest(),
            "software": {"name": "rrte", "version": __version__}, "invalid_mask": 120,
            "rejected_candidates": [{"reason": "straight line (glass edge or liquid surface)", "length_px": 80.0,
                                     "start": [40.0, 60.0], "end": [120.0, 60.0]}]}))
        csvs.append(p)
    _, _, params, like = build_problem(csvs, cfgp)
    lp = LogPosterior(params, like)
    fit = fit_map(lp, params, n_starts=1, maxeval=200)
    assert fit.converged, fit.reason
    fit.extra["likelihood"] = like.settings()  # as rrte fit stores them
    fit.write_json(out / "fit.json")
    bad = fit_map(lp, params, n_starts=1, maxeval=8)
    assert not bad.converged
    bad.write_json(out / "fit_bad.json")
    sd = np.array([fit.laplace_sd[n] for n in params.names])
    # a short chain: 10 tau and a 30 % tau change are this test's (loose) convergence criterion
    post = sample_posterior(lp, params, np.asarray(fit.theta), nwalkers=8, backend_path=out / "post.h5",
                            max_steps=400, check_every=25, target_tau=10, tau_rtol=0.3, progress=False, start_sd=sd)
    assert post.summary["converged"], post.summary["reason"]
    post.write_json(out / "post.json")
    capped = sample_posterior(lp, params, np.asarray(fit.theta), nwalkers=8, backend_path=out / "capped.h5",
                              max_steps=30, check_every=25, progress=False, start_sd=sd)
    assert capped.summary["cap_hit"]
    capped.write_json(out / "capped.json")
    return dict(dir=out, config=cfgp, images=images, csvs=csvs, fit=out / "fit.json", fit_bad=out / "fit_bad.json",
                post=out / "post.h5", summary=out / "post.json", capped=out / "capped.h5",
                capped_summary=out / "capped.json", fm=fm, fit_result=fit, post_summary=post.summary)


def _argv(inp, out, *extra, fit=None, posterior=True):
    a = ["report", "-c", str(inp["config"]), "--images", *map(str, inp["images"]),
         "--centerlines", *map(str, inp["csvs"]), "--fit", str(fit or inp["fit"]), "-o", str(out), "--quiet"]
    if posterior:
        a += ["--posterior", str(inp["post"]), "--summary", str(inp["summary"])]
    return a + list(extra)


# ----------------------------------------------------------------------------- the full report
@pytest.fixture(scope="module")
def full(inputs):
    out = inputs["dir"] / "report.html"
    figs = inputs["dir"] / "figures"
    figs.mkdir()
    # the library entry point (the CLI is exercised by the tests below); it returns the numbers too
    data = report.write_report(out, inputs["config"], inputs["images"], inputs["csvs"], inputs["fit"],
                               posterior=inputs["post"], summary=inputs["summary"], figures_dir=figs,
                               render_sub_rays=4)
    return out.read_text(), data, figs


def test_header_and_provenance(inputs, full):
    html, _, _ = full
    d = parse(html)
    assert d.by_id("experiment-name")["text"].strip() == "bouncing_330"
    assert d.by_id("config-sha256")["text"].strip() == hashlib.sha256(inputs["config"].read_bytes()).hexdigest()
    assert __version__ in d.by_id("software-version")["text"]
    from pipeline.physics import index_table
    line = d.by_id("index-table")["text"]
    assert "ICUMSA" in line and "589 nm" in line and index_table.builtin().sha256[:12] in line
    assert d.by_id("report-date")["text"].strip()[:4].isdigit()
    rows = d.inside("inputs", "tr")
    table = " ".join(r["text"] for r in rows)
    for p in [*inputs["images"], *inputs["csvs"], inputs["fit"], inputs["post"], inputs["summary"]]:
        assert str(p) in table and hashlib.sha256(p.read_bytes()).hexdigest() in table
    # self-contained: no external resources
    assert "<link" not in html and "<script" not in html and 'src="http' not in html
    assert all(is_png(e["attrs"]["src"]) for e in d.elements if e["tag"] == "img")


def test_every_section_is_present(inputs, full):
    html, _, figs = full
    d = parse(html)
    photos = [e for e in d.by_class("photo-overlay") if e["tag"] == "figure"]
    assert [e["id"] for e in photos] == ["photo-0", "photo-1"]
    for k in range(2):
        assert len(d.inside(f"photo-{k}", "img")) == 1
        assert d.inside(f"photo-{k}") and [e for e in d.inside(f"photo-{k}") if "n-candidates" in e["cls"]][0]["text"] == "1"
        assert [e for e in d.inside(f"photo-{k}") if "n-draws" in e["cls"]][0]["text"] == "50"
    for id_ in ("residual-plot", "profile-plot", "corner-plot", "trace-plot"):
        assert d.by_id(id_)["tag"] == "img" and is_png(d.by_id(id_)["attrs"]["src"])
    for id_ in ("fit-diagnostics", "sampler-diagnostics", "tau-table"):
        assert "convergence" in d.by_id(id_)["parents"]
    tau_rows = d.inside("tau-table", "tr")[1:]
    assert [r["text"].split()[0] for r in tau_rows] == ["D", "h0"]
    reps = [e for e in d.by_class("reproduction") if e["tag"] == "figure"]
    assert [e["id"] for e in reps] == ["reproduction-0", "reproduction-1"]
    assert len(d.by_class("reproduction-table")) == 2
    # a converged fit and posterior: nothing is flagged
    assert d.by_id("fit-status")["text"].strip() == "converged"
    assert d.by_id("posterior-status")["text"].strip() == "converged"
    assert not d.by_class("not-converged") and not d.by_class("untrusted")
    names = {p.name for p in figs.iterdir()}
    assert {"photo_0.png", "residuals.png", "profiles.png", "corner.png", "trace.png", "reproduction_1.png"} <= names


def test_parameter_table_units_intervals_truth(inputs, full):
    html, _, _ = full
    d = parse(html)
    rows = [e for e in d.inside("parameter-table", "tr") if "param-row" in e["cls"]]
    by = {(r["attrs"]["data-name"], r["attrs"]["data-unit"]): r for r in rows}
    assert set(by) >= {("D", "1e-10 m^2/s"), ("h0", "m")}
    assert [n for n, _ in by].count("D") == 1  # once, in the corner plot's unit
    summ = inputs["post_summary"]["parameters"]
    est = inputs["fit_result"].estimates

    def cells(row):
        return {c: next(e["text"] for e in _row_cells(d, row) if c in e["cls"])
                for c in ("map", "median", "ci68", "ci95", "truth")}

    for (name, unit), f in ((("D", "1e-10 m^2/s"), 1e10), (("h0", "m"), 1.0)):
        c = cells(by[(name, unit)])
        assert float(c["map"]) == pytest.approx(est[name] * f, rel=1e-3)  # 4 significant digits shown
        assert float(c["median"]) == pytest.approx(summ[name]["median"] * f, rel=1e-3)
        lo68, hi68 = map(float, c["ci68"].strip("[]").split(","))
        lo95, hi95 = map(float, c["ci95"].strip("[]").split(","))
        assert lo95 <= lo68 < float(c["median"]) < hi68 <= hi95
        assert lo68 == pytest.approx(summ[name]["ci68"][0] * f, rel=1e-3)
        assert hi95 == pytest.approx(summ[name]["ci95"][1] * f, rel=1e-3)
    # truth from the EXR header's scene config
    assert float(cells(by[("D", "1e-10 m^2/s")])["truth"]) == pytest.approx(TRUE_D * 1e10, rel=1e-3)
    assert float(cells(by[("h0", "m")])["truth"]) == pytest.approx(TRUE_H0, rel=1e-3)


def test_residual_correlation_of_independent_noise_is_none(inputs, full):
    # the photos' noise is independent with the standard errors the likelihood assumes: no correlation left
    html, data, _ = full
    rc = data.residual_correlation
    assert abs(rc["kappa2"] - 1.0) < 3 * rc["null_sd"] and not rc["detected"]
    assert rc["dof"] == rc["blocks"] - 2  # D and h0 fitted
    assert rc["D_interval"] == "posterior" and rc["D_ci95_widened"][0] <= rc["D_ci95"][0]
    assert rc["text"].startswith("none detected") and rc["text"] in parse(html).by_id("fit-diagnostics")["text"]


def test_sampler_table_counts_the_samples_of_the_summary(inputs, full):
    d = parse(full[0])
    chain_row = next(e for e in d.inside("sampler-diagnostics", "td") if "walkers" in e["text"])
    assert f"{inputs['post_summary']['n_samples']} samples" in chain_row["text"]


def test_intervals_print_digits_enough_to_place_the_truth():
    # the issue's case: h0's 68 % interval [0.0300012, 0.03002] beside a truth of 0.03
    lo, hi = 0.0300012, 0.0300200
    d = report._interval_digits([lo, hi])
    assert float(report._fmt(lo, d)) > 0.03 and float(report._fmt(hi, d)) > float(report._fmt(lo, d))
    # resolved to 1 % of the width, and never fewer than 4 digits
    assert abs(float(report._fmt(lo, d)) - lo) <= 0.01 * (hi - lo)
    assert report._interval_digits([1.0, 2.0]) == 4 and report._interval_digits(None) == 4


def test_fit_evaluations_are_told_in_words():
    fitd = {"evaluations": {"total": 4232, "global": 0, "local": 231},
            "extra": {"noise_rounds": 3, "first_stage": {"evaluations": 3500}}}
    text = report._evaluations_text(fitd)
    assert text.startswith("4232 evaluations of the log posterior") and "3500" in text and "3 round" in text
    assert "local polish 231" in text
    assert "global search, 12 by the local" in report._evaluations_text({"evaluations": {"total": 20, "global": 8, "local": 12}})


def _row_cells(d: _Dom, row: dict) -> list[dict]:
    i = d.elements.index(row)
    out = []
    for e in d.elements[i + 1:]:
        if e["tag"] == "tr":
            break
        out.append(e)
    return out


def test_report_numbers_against_independent_answers(inputs, full):
    _, data, _ = full
    fm = inputs["fm"]
    for ph in data.photos:
        # the data are the truth plus N(0, 0.3 px) noise with sigma = 0.3 px in the CSV: at the MAP
        # chi^2/N ~ 1 with sd sqrt(2/N) (2 fitted parameters over ~130 points shift it by ~1.5 %)
        n = ph.stats["n"]
        assert n == len(ph.centerline.s)
        assert abs(ph.stats["chi2_per_point"] - 1.0) < 4 * math.sqrt(2.0 / n)
        assert ph.stats["rms_px"] == pytest.approx(SIGMA_PX, rel=4 / math.sqrt(2 * n))
    for k, pr in enumerate(data.profiles):
        # the report's profile is the fitted forward model's (pipeline.infer.forward.profile on its grid of
        # 2^k + 1 nodes): they share the nodes z = i H / 8 (i = 0..8), where both are the same closed form
        z_fm, n_fm = fm.profile(data.fit["estimates"], k)
        common = np.arange(0, 201, 25)
        on_fm = np.arange(0, len(z_fm), (len(z_fm) - 1) // 8)
        assert np.allclose(pr["z"][common], z_fm[on_fm], rtol=0, atol=1e-15)
        assert np.allclose(pr["n_map"][common], n_fm[on_fm], rtol=0, atol=1e-12)
        b = pr["n_band"]
        assert np.all(b[0] <= b[1]) and np.all(b[1] <= b[3]) and np.all(b[3] <= b[4])
    for rep in data.reproductions:
        # two independent computations of the beam as seen at the MAP: the stratified forward model
        # (exact path, RK4 camera rays) and the renderer's truth (dp45 at rtol 1e-10, refracted
        # projection). Polyline chords at 0.6 px spacing with a ~600 px curvature radius differ by
        # < 1e-4 px, so 0.01 px bounds the median; the 90th percentile includes the reflection corners.
        assert rep["stats"]["forward_vs_render_median_abs_px"] < 0.01
        assert rep["stats"]["forward_vs_render_p90_abs_px"] < 0.05
        # then the photo's differences to both are the same noise
        assert rep["stats"]["photo_minus_render_rms_px"] == pytest.approx(rep["stats"]["photo_minus_map_rms_px"],
                                                                          rel=0.05)


def test_not_converged_posterior_is_flagged(inputs, tmp_path):
    out = tmp_path / "r.html"
    argv = _argv(inputs, out, "--no-reproduction", "--max-draws", "10", posterior=False)
    argv += ["--posterior", str(inputs["capped"]), "--summary", str(inputs["capped_summary"])]
    assert cli.main(argv) == 0
    d = parse(out.read_text())
    assert d.by_id("fit-status")["text"].strip() == "converged"
    st = d.by_id("posterior-status")
    assert "not-converged" in st["cls"] and st["text"].strip() == "NOT CONVERGED"
    assert "max_steps" in d.by_id("posterior-banner")["text"]
    rows = [e for e in d.inside("parameter-table", "tr") if "param-row" in e["cls"]]
    for r in rows[:3]:
        cells = _row_cells(d, r)
        assert all("untrusted" in c["cls"] for c in cells if c["cls"] & {"median", "ci68", "ci95"})
        assert all("untrusted" not in c["cls"] for c in cells if "map" in c["cls"])
    assert "YES" in d.by_id("sampler-diagnostics")["text"]  # cap hit
    assert d.by_id("reproduction-missing")


def test_not_converged_fit_is_flagged_and_map_only(inputs, tmp_path):
    out = tmp_path / "r.html"
    assert cli.main(_argv(inputs, out, "--no-reproduction", fit=inputs["fit_bad"], posterior=False)) == 0
    d = parse(out.read_text())
    st = d.by_id("fit-status")
    assert "not-converged" in st["cls"] and st["text"].strip() == "NOT CONVERGED"
    assert "not trustworthy" in d.by_id("fit-banner")["text"]
    maps = [c for c in d.by_class("map") if c["tag"] == "td"]
    assert maps and all("untrusted" in c["cls"] for c in maps)
    assert "NOT CONVERGED" in d.by_id("fit-diagnostics")["text"]
    assert d.by_id("corner-missing") and d.by_id("sampler-missing")
    assert [e for e in d.elements if "n-draws" in e["cls"]][0]["text"] == "0"
    assert d.by_id("posterior-status")["text"].startswith("none given")


def test_bad_inputs_name_the_file_and_leave_nothing(inputs, tmp_path, capsys):
    out = tmp_path / "r.html"
    cases = []
    missing = tmp_path / "nope.json"
    cases.append((_argv(inputs, out, fit=missing, posterior=False), "nope.json"))
    broken = tmp_path / "broken.json"
    broken.write_text("{not json")
    cases.append((_argv(inputs, out, fit=broken, posterior=False), "broken.json"))
    bad_csv = tmp_path / "bad.csv"
    bad_csv.write_text("s_px,x_px\n0,1\n1,2\n2,3\n")
    a = _argv(inputs, out, posterior=False)
    a[a.index(str(inputs["csvs"][1]))] = str(bad_csv)
    cases.append((a, "bad.csv"))
    not_h5 = tmp_path / "post.h5"
    not_h5.write_text("not hdf5")
    cases.append((_argv(inputs, out, posterior=False) + ["--posterior", str(not_h5)], "post.h5"))
    a = _argv(inputs, out, posterior=False)
    a.remove(str(inputs["images"][1]))
    cases.append((a, "1 images"))
    for argv, name in cases:
        assert cli.main(argv) == 2, name
        err = capsys.readouterr().err
        assert name in err and "Traceback" not in err, err
        assert not out.exists() and not list(tmp_path.glob(".r.html*"))
    with pytest.raises(InputError, match="nope.json"):
        report.build_report(inputs["config"], inputs["images"], inputs["csvs"], missing)


def test_reads_rrte_extract_csv_with_flagged_rows(inputs, tmp_path):
    """The extraction's own CSV format (sigma_x_px, ..., NaN in flagged rows) and its sidecar."""
    from pipeline.measure import centerline as clmod

    src = clmod.read_centerline_csv(inputs["csvs"][0])  # the fit-format CSV of photo 0
    n = len(src["s_px"])
    flags = np.zeros(n, np.int64)
    flags[[5, 6, 20]] = clmod.FLAG_OUTLIER
    flags[30] = clmod.FLAG_SATURATED  # a warning flag: the point stays valid
    x = src["x_px"].copy()
    x[[5, 6]] = np.nan  # what the extraction writes where a profile fit failed
    sig = np.full(n, SIGMA_PX)
    cl = clmod.Centerline(s=src["s_px"], x=x, y=src["y_px"], x_undist=x, y_undist=src["y_px"], sigma_perp=sig,
                          sigma_x=sig, sigma_y=sig, sigma_x_undist=sig, sigma_y_undist=sig, nx=np.zeros(n), ny=np.ones(n),
                          width=np.full(n, 2.0), intensity=np.ones(n), flags=flags)
    csv = tmp_path / "extracted.csv"
    clmod.write_centerline_csv(csv, cl)
    (tmp_path / "extracted.json").write_text(json.dumps({"invalid_mask": clmod.FLAG_INVALID, "rejected_candidates": []}))
    c = report.read_centerline(csv)
    assert len(c.s) == n - 3 and len(c.flagged) == 1  # rows 5, 6 have no position to draw
    assert np.allclose(c.sigma, SIGMA_PX)
    data = report.analyse(inputs["config"], inputs["images"], [csv, inputs["csvs"][1]], inputs["fit"], reproduce=False)
    assert data.photos[0].stats["n"] == n - 3
    assert abs(data.photos[0].stats["chi2_per_point"] - 1.0) < 4 * math.sqrt(2.0 / (n - 3))
    # a NaN in a row that is not flagged is malformed input
    flags[5] = 0
    clmod.write_centerline_csv(csv, cl)
    with pytest.raises(InputError, match="extracted.csv:7"):
        report.read_centerline(csv)


def test_guided_centerlines_are_stated_with_what_the_guide_rejected(inputs, tmp_path, capsys):
    """Sidecars of ``rrte extract --guide`` (info.guide and the guide's counts): the report says the
    centerlines were guided and how many points the guide rejected, per photo and in all."""
    csvs = []
    for k, (p, pts, seg) in enumerate(zip(inputs["csvs"], (12, 5), (1, 2))):
        q = tmp_path / p.name
        q.write_bytes(p.read_bytes())
        side = json.loads(p.with_suffix(".json").read_text())
        side["info"] = {"guide": "fit MAP", "guide_photo": f"photo {k} of fit.times",
                        "guide_rejected_points": pts, "guide_rejected_segments": seg}
        q.with_suffix(".json").write_text(json.dumps(side))
        csvs.append(q)
    out = tmp_path / "r.html"
    argv = ["report", "-c", str(inputs["config"]), "--images", *map(str, inputs["images"]), "--centerlines",
            *map(str, csvs), "--fit", str(inputs["fit"]), "-o", str(out), "--quiet", "--no-reproduction"]
    assert cli.main(argv) == 0
    said = "centerlines guided by the fit MAP (all photos); the guide rejected 17 ridge points (3 segments)"
    assert said in capsys.readouterr().out
    page = out.read_text()
    assert said in " ".join(page.split())  # the fit diagnostics' "centerlines" row
    d = parse(page)
    caps = [" ".join(e["text"].split()) for e in d.by_class("guide")]
    assert caps == ["guided by the fit MAP, which rejected 12 ridge points (1 segment)",
                    "guided by the fit MAP, which rejected 5 ridge points (2 segments)"], caps
    # the same centerlines without a guide: no such words
    assert cli.main(_argv(inputs, tmp_path / "plain.html", "--no-reproduction", posterior=False)) == 0
    assert "guided by" not in (tmp_path / "plain.html").read_text() and not parse((tmp_path / "plain.html").read_text()).by_class("guide")

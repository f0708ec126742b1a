"""``medium.index_table`` (pipeline.physics.index_table): a user's n(w) table against truth.

The built-in table given back as a user table must change nothing (to the bit); a shifted or a
glycerol-like table must give exactly the n(z) that scipy's PCHIP through its rows gives at the
profile's mass fractions; a table linear in w turns the erf profile into a closed-form n(z),
whose ray keeps the Snell invariant and turns at the closed-form height; bad tables are named.
"""

import copy

import numpy as np
import pytest
import yaml
from conftest import CONFIGS
from scipy.interpolate import PchipInterpolator
from scipy.special import erfc, erfcinv

from pipeline import config
from pipeline.errors import InputError
from pipeline.infer import forward
from pipeline.optics import scene as sc
from pipeline.optics import tracer as tr
from pipeline.physics import diffusion, index_table, sucrose
from pipeline.physics import medium as md

BUILTIN_POINTS = [[float(w), float(n)] for w, n in zip(sucrose.W_NODES, sucrose.N_NODES)]
META = dict(source="test rows", temperature_C=20.0, wavelength_nm=589.0)
#: glycerol-like rows (w, n) to w = 0.9, beyond the sucrose table's 0.85: test numbers of the
#: right size (n_D of aqueous glycerol rises ~0.0125-0.015 per 10 %), not a reference table
GLYCEROL_LIKE = [[0.0, 1.3330], [0.1, 1.3448], [0.2, 1.3575], [0.3, 1.3707], [0.4, 1.3841], [0.5, 1.3981],
                 [0.6, 1.4129], [0.7, 1.4277], [0.8, 1.4424], [0.9, 1.4575]]


@pytest.fixture(scope="module")
def cfg():
    return config.load(CONFIGS / "bouncing_330.yaml")


def _with_table(cfg, points=None, **medium):
    c = copy.deepcopy(cfg)
    if points is not None:
        c["medium"]["index_table"] = dict(META, points=points)
    c["medium"].update(medium)
    return c


def _write(tmp_path, cfg_dict, name="c.yaml"):
    f = tmp_path / name
    f.write_text(yaml.safe_dump(cfg_dict, sort_keys=False))
    return f


def _assert_load_fails(f, words):
    """Loading config ``f`` fails with one line that names the file and holds every word."""
    with pytest.raises(InputError) as exc:
        config.load(f)
    msg = str(exc.value)
    assert msg.startswith(f"{f}:") and "\n" not in msg, msg
    for w in words:
        assert w in msg, (w, msg)


def test_the_builtin_table_given_by_the_user_changes_no_bit(cfg):
    user = _with_table(cfg, BUILTIN_POINTS)
    table = index_table.from_medium(user["medium"])
    assert not table.builtin and table.sha256 == index_table.builtin().sha256  # the numbers' hash
    H = cfg["tank"]["liquid_height"]
    z = np.linspace(0.0, H, 513)
    np.testing.assert_array_equal(diffusion.index_profile(z, user["medium"], H),
                                  diffusion.index_profile(z, cfg["medium"], H))
    # the renderer's liquid and a ray traced through it
    a, b = md.liquid_from_config(cfg), md.liquid_from_config(user)
    np.testing.assert_array_equal(a.table, b.table)
    st = tr.settings_from_config(cfg)
    pa = tr.trace(sc.tank_scene(cfg, liquid=a), cfg["laser"]["position"], cfg["laser"]["direction"], st)
    pb = tr.trace(sc.tank_scene(user, liquid=b), user["laser"]["position"], user["laser"]["direction"], st)
    np.testing.assert_array_equal(pa.points, pb.points)
    # the fit's forward model (its Numba PCHIP gets the user's arrays)
    np.testing.assert_array_equal(forward.build_forward_model(user)({}, 0), forward.build_forward_model(cfg)({}, 0))


def test_shifted_and_glycerol_like_tables_give_scipys_pchip_of_their_rows(cfg):
    H = cfg["tank"]["liquid_height"]
    z = np.linspace(0.0, H, 257)
    dn = 1e-4  # the size of the disagreement between published sucrose tables (issue 14)
    shifted = [[w, n + dn] for w, n in BUILTIN_POINTS]
    for points, extra in ((shifted, {}), (GLYCEROL_LIKE, dict(w_bottom=0.88))):
        user = _with_table(cfg, points, **extra)
        w = diffusion.concentration(z, user["medium"], H)
        rows = np.array(points)
        want = PchipInterpolator(rows[:, 0], rows[:, 1])(w)  # hand-computed: scipy on the raw rows
        got = diffusion.index_profile(z, user["medium"], H)
        assert np.abs(got - want).max() <= 1e-15
        # the fit's fast path (Numba PCHIP of the same table) gives the same bits as the general one
        fm = forward.build_forward_model(user)
        np.testing.assert_array_equal(fm.profile({}, 0)[1], got)
    # a shift of dn shifts n(z) by dn (PCHIP slopes see only differences) ...
    n0 = diffusion.index_profile(z, cfg["medium"], H)
    n1 = diffusion.index_profile(z, _with_table(cfg, shifted)["medium"], H)
    assert np.abs(n1 - n0 - dn).max() < 1e-15
    # ... and moves the predicted beam (the camera looks through the liquid-glass face, whose
    # refraction changes with n): measured 0.032 px at most, 0.004 px median, the "up to 0.05 px"
    # of issue 14
    moved = forward.build_forward_model(_with_table(cfg, shifted))({}, 0) - forward.build_forward_model(cfg)({}, 0)
    assert np.abs(moved).max() > 0.01


def test_ray_through_a_linear_table_keeps_the_closed_form_invariant_and_turning_height():
    # n(w) = a + b w (PCHIP of collinear rows is that line) and the erf profile make n(z) the
    # closed form a + b (w_top + dW/2 erfc((z - h0)/L)); a ray launched upward turns where
    # n(z) = n(z0) cos(theta0) (Snell invariant of a stratified medium)
    a, b = 1.3330, 0.20
    tank = dict(inner_length=0.40, inner_width=0.10, inner_height=0.15, liquid_height=0.08, wall_thickness=0.005,
                bottom_thickness=0.005, glass_index=1.5168, air_index=1.0)
    base = config.load(CONFIGS / "bouncing_330.yaml")
    wb, h0, s0, D, t = 0.5, 0.03, 0.002, 4.6e-10, 86400.0
    c = copy.deepcopy(base)
    c["tank"].update(tank)
    c["medium"].update(model="erf", w_bottom=wb, w_top=0.0, h0=h0, sigma0=s0, D=D, time=t,
                       index_table=dict(META, points=[[w, a + b * w] for w in (0.0, 0.25, 0.5, 0.75, 0.9)]))
    table = index_table.from_medium(c["medium"])
    w = np.random.default_rng(1).uniform(0.0, 0.9, 1000)
    assert np.abs(table.refractive_index(w) - (a + b * w)).max() < 1e-15
    L = np.sqrt(2 * s0**2 + 4 * D * t)

    def n_exact(z):
        return a + b * 0.5 * wb * erfc((z - h0) / L)

    liquid = md.liquid_from_config(c)
    z0 = 0.032
    d = np.array([1.0, 0.0, 0.1])
    scene = sc.tank_scene({"tank": tank, "laser": {"position": [0.001, 0.05, z0], "direction": list(d)}},
                          liquid=liquid)
    p = tr.trace(scene, [0.001, 0.05, z0], d, tr.TraceSettings(method="dp45", rtol=1e-13, atol=1e-15, step=2e-4,
                                                              max_length=0.35))
    inside = (p.points[:, 0] > 1e-9) & (p.points[:, 0] < 0.4 - 1e-9) & (p.points[:, 2] > 0.0)
    P, Dn = p.points[inside], p.directions[inside]
    beta = n_exact(z0) * d[0] / np.linalg.norm(d)
    inv = n_exact(P[:, 2]) * np.hypot(Dn[:, 0], Dn[:, 1])
    # the tracer's spline of n(z) on 2049 nodes vs the closed form (measured 3e-12)
    assert np.abs(inv / beta - 1).max() < 1e-10
    z_turn = h0 + L * erfcinv(2 * (beta - a) / (b * wb))
    assert z_turn - z0 > 1e-3  # a real rise, whose height the table sets
    # the apex of the parabola through the three highest recorded points (the polyline's own top
    # point lies 3e-8 m below the apex; the parabola's apex is measured 2e-13 m from z_turn)
    top = int(np.argmax(P[:, 2]))
    assert 0 < top < len(P) - 1
    c2, c1, c0 = np.polyfit(P[top - 1:top + 2, 0] - P[top, 0], P[top - 1:top + 2, 2], 2)
    apex = c0 - c1 * c1 / (4 * c2)
    assert abs(apex - z_turn) < 1e-11, (apex, z_turn)


def test_model_table_samples_of_a_linear_n2_profile_give_its_parabola(cfg):
    # model: table with n(z) samples of the closed-form LINEAR_N2 medium n^2 = n0^2 + b z: the
    # ray is its parabola (tests/test_tracer.py), the samples joined by PCHIP being the only error
    n0, b, th, z0 = 1.40, -4.0, 0.2, 0.03
    H = cfg["tank"]["liquid_height"]
    zs = np.linspace(0.0, H, 161)
    c = copy.deepcopy(cfg)
    c["medium"].update(model="table", n_samples={"source": "closed form", "points": [
        [float(z), float(np.sqrt(n0**2 + b * z))] for z in zs]})
    c = config.validate(c)
    liquid = md.liquid_from_config(c)
    d = np.array([np.cos(th), 0.0, np.sin(th)])
    p = tr.trace(sc.single_medium_scene(liquid, 2.0), [0.0, 0.0, z0], d,
                 tr.TraceSettings(method="dp45", rtol=1e-14, atol=1e-16, step=1e-3, max_length=0.4))
    t = p.t
    p0 = np.sqrt(n0**2 + b * z0) * d
    exact = np.stack([p0[0] * t, 0 * t, z0 + p0[2] * t + b * t**2 / 4], -1)
    assert 0.0 < p.points[:, 2].min() and p.points[:, 2].max() < H  # inside the sampled liquid
    assert p.points[:, 2].max() > z0 + 0.015 and p.points[-1, 2] < z0  # it rose, turned and fell
    err = np.abs(p.points - exact).max()
    assert err < 1e-9, err  # measured 6e-11 m over 0.4 m of ray (161 samples, 0.5 mm apart)
    rec = index_table.record_for(c["medium"], H)
    assert rec["kind"] == "n(z) samples" and rec["rows"] == 161 and rec["z_range_m"] == [0.0, H]


@pytest.mark.parametrize("samples,words", [
    (None, ["medium.n_samples", "required for medium.model: table"]),
    (dict(source="s", points=[[0.0, 1.4], [0.05, 1.39]]), ["medium.n_samples.points", "must cover the liquid",
                                                           "0..0.08"]),
    (dict(source="s", points=[[0.0, 1.4], [0.05, 1.39], [0.04, 1.38], [0.1, 1.37]]), ["increase strictly", "row 3"]),
    (dict(points=[[0.0, 1.4], [0.1, 1.37]]), ["missing required key 'source'", "medium.n_samples"]),
])
def test_bad_n_samples_are_named(tmp_path, default_config_text, samples, words):
    data = yaml.safe_load(default_config_text)
    data["medium"] = {"model": "table", **({"n_samples": samples} if samples is not None else {})}
    _assert_load_fails(_write(tmp_path, data), words)


@pytest.mark.parametrize("table,words", [
    (dict(META, points=[[0.0, 1.333]]), ["medium.index_table.points", "list of 2"]),
    (dict(META, points=[[0.0, 1.333], [0.3, 1.38], [0.2, 1.36]]), ["medium.index_table", "increase", "row 3"]),
    (dict(META, points=[[0.0, 1.333], [0.3, 13.8]]), ["medium.index_table.points[1][1]", "out of range", "1.8"]),
    (dict(META, points=[[0.0, 1.333], [1.2, 1.5]]), ["medium.index_table.points[1][0]", "out of range"]),
    (dict(points=[[0.0, 1.333], [0.6, 1.44]], temperature_C=20, wavelength_nm=589), ["missing required key 'source'"]),
    (dict(META), ["medium.index_table", "exactly one of 'points'", "'file'"]),
    (dict(META, points=[[0.0, 1.333], [0.5, 1.42]]), ["medium.w_bottom = 0.6", "out of range of the index table",
                                                        "0..0.5"]),
    (dict(META, file="missing.csv"), ["medium.index_table.file", "missing.csv", "not found"]),
    (dict(META, file="bad.csv"), ["bad.csv:3", "columns w and n"]),
])
def test_bad_tables_are_named(tmp_path, default_config_text, table, words):
    data = yaml.safe_load(default_config_text)
    data["medium"]["index_table"] = table
    (tmp_path / "bad.csv").write_text("w,n\n0.0,1.333\n0.5,one point four\n")
    _assert_load_fails(_write(tmp_path, data), words)


def test_csv_table_next_to_the_config_and_its_record(tmp_path, default_config_text):
    rows = np.array(GLYCEROL_LIKE)
    sub = tmp_path / "tables"
    sub.mkdir()
    (sub / "glycerol.csv").write_text("# glycerol-like test rows\nw,n,note\n"
                                      + "".join(f"{float(w)!r},{float(n)!r},x\n" for w, n in rows))
    data = yaml.safe_load(default_config_text)
    data["medium"].update(w_bottom=0.9, index_table=dict(META, file="tables/glycerol.csv"))
    cfg = config.load(_write(tmp_path, data))
    assert cfg["medium"]["index_table"]["file"] == str(sub / "glycerol.csv")  # resolved next to the config
    t_csv = index_table.from_medium(cfg["medium"])
    t_inline = index_table.from_medium(dict(index_table=dict(META, points=GLYCEROL_LIKE)))
    rec = t_csv.record()
    assert rec == t_inline.record()  # the same numbers and metadata: the same record and hash
    assert rec["w_range"] == [0.0, 0.9] and rec["rows"] == 10 and rec["builtin"] is False
    assert rec["source"] == "test rows" and rec["temperature_C"] == 20.0 and rec["wavelength_nm"] == 589.0
    assert rec["sha256"] != index_table.builtin().sha256
    b = index_table.builtin().record()
    assert b["builtin"] and "ICUMSA" in b["source"] and b["wavelength_nm"] == 589.0 and b["w_range"] == [0.0, 0.85]


def test_fit_bounds_outside_the_table_are_refused_before_the_fit(tmp_path, default_config_text):
    from pipeline.infer import fit

    data = yaml.safe_load(default_config_text)
    data["medium"]["index_table"] = dict(META, points=[[0.0, 1.333], [0.65, 1.45]])
    data["fit"] = {"parameters": {"w_bottom": {"prior": "uniform", "lower": 0.4, "upper": 0.7}}}
    with pytest.raises(InputError, match=r"fit.parameters.w_bottom.upper = 0.7 is outside the index table's w range 0..0.65"):
        fit.load_inference_config(_write(tmp_path, data))
    data["fit"]["parameters"]["w_bottom"]["upper"] = 0.65  # on the last row: allowed
    fit.load_inference_config(_write(tmp_path, data))


def test_a_chain_is_not_continued_after_the_table_file_changed(tmp_path):
    from pipeline.infer.chain import provenance, provenance_difference

    f = tmp_path / "t.csv"
    f.write_text("w,n\n0.0,1.333\n0.7,1.46\n")
    cfg = {"medium": {"model": "series", "index_table": dict(META, file=str(f))}}
    (tmp_path / "c.csv").write_text("a")
    before = provenance(cfg, [tmp_path / "c.csv"], None, 8, ["D"])
    assert before["index_table_sha256"] == index_table.from_medium(cfg["medium"]).sha256
    assert provenance_difference(before, provenance(cfg, [tmp_path / "c.csv"], None, 8, ["D"])) is None
    f.write_text("w,n\n0.0,1.333\n0.7,1.4601\n")  # the config's text stays the same
    after = provenance(cfg, [tmp_path / "c.csv"], None, 8, ["D"])
    assert after["config_sha256"] == before["config_sha256"]
    assert "another index table" in provenance_difference(before, after)
    # a chain written before the record existed is judged by the rest, as before
    old = {k: v for k, v in before.items() if k != "index_table_sha256"}
    assert provenance_difference(old, after) is None


def test_a_sweep_carries_the_base_configs_table_file_to_its_points(tmp_path, default_config_text):
    # the CSV sits next to the base config; the point configs are written elsewhere
    from pipeline.workflow import sweep

    (tmp_path / "base").mkdir()
    (tmp_path / "base" / "t.csv").write_text("w,n\n" + "".join(f"{w},{n}\n" for w, n in GLYCEROL_LIKE))
    data = yaml.safe_load(default_config_text)
    data["medium"]["index_table"] = dict(META, file="t.csv")
    data["fit"] = {"parameters": {"D": {"prior": "loguniform", "lower": 1e-10, "upper": 2e-9, "scale": "log"}}}
    _write(tmp_path / "base", data, "exp.yaml")
    (tmp_path / "sweeps").mkdir()
    (tmp_path / "sweeps" / "s.yaml").write_text(yaml.safe_dump({"base": "../base/exp.yaml",
                                                                 "grid": {"medium.w_bottom": [0.5, 0.88]}}))
    s = sweep.load_sweep(tmp_path / "sweeps" / "s.yaml")
    out = tmp_path / "res" / "p001" / "config.yaml"
    out.parent.mkdir(parents=True)
    cfg = config.load(sweep.write_point_config(s, "p001", out))
    assert cfg["medium"]["w_bottom"] == 0.88  # beyond the built-in table: the CSV's rows were read
    assert index_table.from_medium(cfg["medium"]).record() == index_table.from_medium(
        dict(index_table=dict(META, points=GLYCEROL_LIKE))).record()


def test_bad_table_exits_2_from_the_cli(tmp_path, default_config_text, capsys):
    from pipeline import cli

    data = yaml.safe_load(default_config_text)
    data["medium"]["index_table"] = dict(META, points=[[0.0, 1.333], [0.3, 1.38], [0.3, 1.39]])
    f = _write(tmp_path, data)
    assert cli.main(["simulate", str(f), "-o", str(tmp_path / "x.exr"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "medium.index_table" in err and "Traceback" not in err
    assert not (tmp_path / "x.exr").exists()

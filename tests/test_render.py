"""The renderer against closed forms and its own ground truth."""

import copy
import subprocess
import sys

import numpy as np
import pytest
from conftest import CONFIGS

from pipeline import config, imageio
from pipeline.optics import scene as sc
from pipeline.optics import tracer as tr
from pipeline.physics import fresnel
from pipeline.render import photons as ph
from pipeline.render import render


def _cfg(**camera):
    cfg = config.load(CONFIGS / "bouncing_330.yaml")
    cfg["camera"].update(camera)
    return cfg


@pytest.fixture(scope="module")
def main_branch_render():
    # the default scene at the default pixel scale (fx = 1500 px), main branch only
    cfg = _cfg(width=800, height=500, fx=1500.0)
    cfg["tracer"]["min_branch_weight"] = 1.0
    return cfg, render.render(cfg, progress=False)


def test_ridge_coincides_with_the_projected_truth(main_branch_render):
    cfg, res = main_branch_render
    img, gt = res["beam"], res["truth"]
    px, X = np.array(gt["beam_px"]), np.array(gt["beam_xyz_m"])
    # away from the bounce (where the down and up legs meet) and the walls
    sel = np.array(gt["visible"]) & (X[:, 2] > 0.003) & (X[:, 0] > 0.01) & (X[:, 0] < 0.39)
    assert sel.sum() > 300
    assert gt["miss_m_max"] < 1e-8  # the truth projection itself converged
    px = px[sel]
    offsets, missing = [], 0
    # column-wise centroids; each leg of the bounce is a separate branch of y(x)
    sgn = np.sign(np.diff(px[:, 1]))
    breaks = np.union1d(np.flatnonzero(sgn[1:] != sgn[:-1]) + 1, np.flatnonzero(np.abs(np.diff(px[:, 0])) > 3) + 1)
    for leg in np.split(px, breaks):
        if len(leg) < 4:
            continue
        leg = leg[np.argsort(leg[:, 0])]
        for c in range(int(np.ceil(leg[0, 0])) + 1, int(leg[-1, 0]) - 1):
            yt = np.interp(c, leg[:, 0], leg[:, 1])
            slope = np.interp(c, leg[1:, 0], np.diff(leg[:, 1]) / np.diff(leg[:, 0]))
            r0 = int(np.floor(yt)) - 4
            prof = img[r0:r0 + 10, c]
            if prof.sum() <= 0:
                missing += 1
                continue
            yc = (prof * np.arange(r0, r0 + 10)).sum() / prof.sum()
            offsets.append((yc - yt) / np.hypot(1.0, slope))
    offsets = np.array(offsets)
    assert len(offsets) > 300 and missing < 0.02 * len(offsets), missing
    assert np.sqrt(np.mean(offsets**2)) < 0.1


def test_beam_radiance_matches_the_closed_form():
    """Homogeneous liquid, horizontal beam, camera looking straight at it: the radiance summed
    across the beam is sigma_s Phi P(90 deg) T_cam / n^2 (the n^2 law of basic radiance)."""
    cfg = _cfg(width=64, height=400, fx=3000.0, position=[0.2, -0.6, 0.04], target=[0.2, 0.05, 0.04])
    n_l, sig_s, sig_a, g = 1.36, 0.8, 0.2, 0.6
    cfg["medium"].update(model="homogeneous", n0=n_l, sigma_s=sig_s, sigma_a=sig_a, hg_g=g)
    cfg["laser"].update(position=[-0.05, 0.05, 0.04], direction=[1.0, 0.0, 0.0])
    cfg["tracer"]["min_branch_weight"] = 1.0
    res = render.render(cfg, progress=False)
    cam = res["camera"]
    t = cfg["tank"]
    ng, tw = t["glass_index"], t["wall_thickness"]
    sig_t = sig_s + sig_a
    c = int(round(cam.K[0, 2]))
    rows = np.arange(cam.height)
    o, d = cam.pixel_rays(np.column_stack([np.full(len(rows), c), rows]).astype(float))
    # straight rays with Snell at the faces y = -tw and y = 0: height and Fresnel at the beam plane
    zeta, T_cam, path_l = [], [], []
    for di in d:
        s_t = np.hypot(di[0], di[2])  # sine of the angle to the face normal, in air
        cg, cl = np.sqrt(1 - (s_t / ng) ** 2), np.sqrt(1 - (s_t / n_l) ** 2)
        z = o[0, 2] + di[2] / di[1] * (-tw - o[0, 1]) + di[2] / (ng * cg) * tw + di[2] / (n_l * cl) * 0.05
        zeta.append(z)
        Rs, Rp, Ts1, Tp1, _ = fresnel.fresnel(1.0, ng, di[1])
        _, _, Ts2, Tp2, _ = fresnel.fresnel(ng, n_l, cg)
        # the renderer weights each face by the polarisation-averaged T, face by face
        T_cam.append((0.5 * (Ts1 + Tp1)) * (0.5 * (Ts2 + Tp2)))
        path_l.append(0.05 / cl)
    zeta, T_cam, path_l = map(np.array, (zeta, T_cam, path_l))
    dz = np.abs(np.gradient(zeta))
    # the laser's flux at x = 0.2: Fresnel at air->glass->liquid (normal incidence), attenuation
    f = cfg["laser"]["polarization_s"]
    T_in = 1 - (f * fresnel.fresnel(1.0, ng, 1.0)[0] + (1 - f) * fresnel.fresnel(1.0, ng, 1.0)[1])
    T_in *= 1 - (f * fresnel.fresnel(ng, n_l, 1.0)[0] + (1 - f) * fresnel.fresnel(ng, n_l, 1.0)[1])
    phi = cfg["laser"]["power"] * T_in * np.exp(-sig_t * 0.2)
    P90 = (1 - g * g) / (4 * np.pi * (1 + g * g) ** 1.5)
    L = res["beam"][:, c]
    measured = np.sum(L / (T_cam * np.exp(-sig_t * path_l)) * dz)
    expected = sig_s * phi * P90 / n_l**2
    # The sum over rows is a Riemann sum of the beam's cross-section (sigma ~0.3 mm) at the pixel
    # pitch in the beam plane: 0.5 % off at 0.43 mm/px (fx = 1500), within 0.5 % at 0.21 mm/px
    # (here) and at 0.11 mm/px, i.e. converging as the pixels shrink; photons along the sub-rays
    # are staggered by a stratified phase so their 0.2 mm spacing does not alias with the kernel.
    assert measured == pytest.approx(expected, rel=5e-3)


def test_random_walk_flux_balances_the_deterministic_branches():
    """Photons with Russian roulette on Fresnel and absorption (no scattering) leave the scene
    with the flux the deterministic branch tracer predicts, within binomial error."""
    cfg = _cfg()
    cfg["medium"].update(sigma_s=0.0, sigma_a=3.0)
    cfg["medium"]["sigma_s"] = 1e-12  # the walk needs sigma_t > 0; scattering is negligible
    liquid = render.md.liquid_from_config(cfg)
    scene = sc.tank_scene(cfg, liquid=liquid)
    st = tr.settings_from_config(cfg)
    st.min_branch_weight, st.max_branches = 1e-6, 2000
    paths = tr.trace_branches(scene, cfg["laser"]["position"], cfg["laser"]["direction"], st)
    leaving = sum(p.transmittance[-1] for p in paths if p.status == "left_world")
    N = 40000
    _, bal = ph.random_walk_photons(cfg, scene, N, seed=3)
    frac = bal["escaped"] / bal["emitted"]
    sd = np.sqrt(leaving * (1 - leaving) / N)
    assert abs(frac - leaving) < 4 * sd + 1e-4  # 1e-4: branches below 1e-6 weight not traced
    assert bal["escaped"] + bal["absorbed"] == pytest.approx(bal["emitted"], rel=1e-12)


def test_non_absorbing_scene_returns_all_flux():
    cfg = _cfg()
    cfg["medium"].update(sigma_s=5.0, sigma_a=0.0)
    scene = sc.tank_scene(cfg)
    _, bal = ph.random_walk_photons(cfg, scene, 4000, seed=5, max_orders=1000)
    assert bal["absorbed"] == 0.0
    assert bal["escaped"] == pytest.approx(bal["emitted"], rel=1e-12)


def test_multiple_scattering_noise_falls_as_one_over_sqrt_n():
    cfg = _cfg(width=48, height=30, fx=150.0)
    cfg["medium"].update(sigma_s=4.0, sigma_a=0.1, hg_g=0.3)
    cfg["render"].update(mode="multiple", sub_rays=1, kernel_radius=3e-3)
    cfg["render"]["photon_spacing"] = 1e-2
    diffs = {}
    for N in (4000, 16000):
        imgs = []
        for seed in (11, 12):
            c = copy.deepcopy(cfg)
            c["render"].update(photons=N, walk_seed=seed)
            imgs.append(render.render(c, progress=False)["beam"])
        diffs[N] = imgs[0] - imgs[1]
    mask = np.abs(diffs[16000]) > 0
    assert mask.sum() > 200
    v1, v2 = diffs[4000][mask].var(), diffs[16000][mask].var()
    # variance ratio 4 for 1/sqrt(N) noise; with n effectively independent pixels the log of a
    # ratio of sample variances has sd ~ sqrt(2/n + 2/n); pixels closer than the kernel share
    # photons, so take n = pixels / 4
    n = mask.sum() / 4
    assert abs(np.log(v1 / v2) - np.log(4.0)) < 4 * np.sqrt(4 / n)


@pytest.mark.parametrize("edit,words", [
    (lambda c: c["camera"].update(target=[1.2, -0.6, 0.04]), "sees no part of the tank"),
    (lambda c: c["camera"].update(target=[0.2, -1.5, 0.04]), "behind the camera"),
    (lambda c: c["laser"].update(position=[-0.05, 0.05, 0.12], direction=[1.0, 0.0, 0.0]), "never enters the liquid"),
    (lambda c: c["render"].update(photons=10**9, mode="multiple"), "would need about"),
])
def test_bad_scenes_exit_2_and_write_nothing(tmp_path, edit, words):
    import yaml
    cfg = config.read_yaml(CONFIGS / "bouncing_330.yaml")[0]
    cfg.setdefault("camera", {}).update(width=64, height=40)
    cfg.setdefault("render", {})
    full = config.load(CONFIGS / "bouncing_330.yaml")
    for k in ("camera", "render"):
        cfg[k] = {**full[k], **cfg[k]}
    edit(cfg)
    f = tmp_path / "c.yaml"
    f.write_text(yaml.safe_dump(cfg))
    out = tmp_path / "img.exr"
    r = subprocess.run([sys.executable, "-m", "pipeline.cli", "simulate", str(f), "-o", str(out), "--quiet"],
                       capture_output=True, text=True)
    assert r.returncode == 2, r.stderr
    assert words in r.stderr and "Traceback" not in r.stderr
    assert not out.exists() and list(tmp_path.iterdir()) == [f]


def test_unwritable_output_exits_2(tmp_path):
    r = subprocess.run([sys.executable, "-m", "pipeline.cli", "simulate", str(CONFIGS / "bouncing_330.yaml"),
                        "-o", "/nonexistent/dir/img.exr", "--quiet"], capture_output=True, text=True)
    assert r.returncode == 2 and "does not exist" in r.stderr


def test_simulate_writes_exr_with_truth_preview_and_photo(tmp_path):
    import yaml
    cfg = config.read_yaml(CONFIGS / "bouncing_330.yaml")[0]
    cfg["camera"] = {"width": 160, "height": 100, "fx": 187.5}
    cfg["render"] = {"sub_rays": 8}
    cfg["photo"] = {"capture_time": "2014-05-06T07:08:09"}
    f = tmp_path / "c.yaml"
    f.write_text(yaml.safe_dump(cfg))
    exr, png, jpg = tmp_path / "i.exr", tmp_path / "p.png", tmp_path / "f.jpg"
    r = subprocess.run([sys.executable, "-m", "pipeline.cli", "simulate", str(f), "-o", str(exr), "--preview",
                        str(png), "--photo", str(jpg), "--quiet"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    chans, attrs = imageio.read_exr(exr)
    assert {"R", "G", "B", "truth.dist_px", "truth.depth_m"} <= set(chans)
    assert chans["G"].dtype == np.float32 and chans["G"].shape == (100, 160)
    truth = imageio.header_json(attrs, "truth")
    cfg_back = imageio.header_json(attrs, "config")
    assert cfg_back["name"] == "bouncing_330" and len(truth["beam_px"]) > 10
    # the n(w) table the render used (here the built-in one) is in the header (docs/formats.md)
    from pipeline.physics import index_table
    assert imageio.header_json(attrs, "index_table") == index_table.builtin().record()
    # the truth distance channel is zero on the projected centerline
    px = np.array(truth["beam_px"])[np.array(truth["visible"])]
    u, v = np.round(px[len(px) // 2]).astype(int)
    assert chans["truth.dist_px"][v, u] < 0.75
    img, meta = imageio.read_image(jpg)
    assert img.shape[:2] == (100, 160)
    assert meta["capture_time"].isoformat().startswith("2014-05-06T07:08:09")
    from pipeline.render.preview import read_crop
    x0, y0, x1, y1 = read_crop(png)  # cropped to the tank (tests/test_preview.py)
    assert imageio.read_image(png)[0].shape[:2] == (y1 - y0, x1 - x0) and 0 < x1 - x0 <= 160 and 0 < y1 - y0 <= 100


def test_photo_like_keeps_colours_and_clips_the_core():
    from pipeline.render import photo
    cfg = {"photo": dict(seed=0, full_well=20000.0, saturation=0.5, ambient=0.0, read_noise=0.0)}
    for ch in range(3):
        rgb = np.zeros((40, 40, 3))
        rgb[..., ch] = 1.0
        img = photo.photo_like(rgb, cfg)[10:30, 10:30].reshape(-1, 3).mean(0)
        assert img.argmax() == ch and img[ch] > 150 and np.delete(img, ch).max() < 2
    cfg["photo"]["saturation"] = 2.0
    rgb = np.zeros((40, 40, 3))
    rgb[..., 1] = 1.0
    assert photo.photo_like(rgb, cfg)[20, 20, 1] == 255


def _board_hit(scene, cam, uv, plane_y):
    from scipy.optimize import brentq

    from pipeline.optics import stratified
    o, d = cam.pixel_rays(np.asarray(uv, float)[None])
    p = stratified.trace_stratified(scene, o[0], d[0], max_length=3.0, error_estimate=False)
    pos, s, _ = p.sample(2e-3)
    g = pos[:, 1] - plane_y
    j = np.flatnonzero((g[:-1] < 0) & (g[1:] >= 0))
    if len(j) == 0:
        return None
    sj = brentq(lambda ss: p.point_at(ss)[1] - plane_y, s[j[0]], s[j[0] + 1], xtol=1e-14)
    q = p.point_at(sj)
    return np.array([q[0], q[2]])


def _predict_corner(scene, cam, xz, plane_y):
    """Pixel whose ray, traced by the exact stratified solver, hits board point xz (Newton)."""
    u = cam.project(np.array([[xz[0], plane_y, xz[1]]]))[0]
    for _ in range(20):
        r = _board_hit(scene, cam, u, plane_y)
        if r is None:
            return None
        r = r - xz
        if np.hypot(*r) < 1e-10:
            return u
        h = 1e-3
        ra, rb = _board_hit(scene, cam, u + [h, 0], plane_y), _board_hit(scene, cam, u + [0, h], plane_y)
        if ra is None or rb is None:
            return None
        J = np.column_stack([(ra - xz - r) / h, (rb - xz - r) / h])
        u = u - np.linalg.solve(J, r)
    return None


def test_checkerboard_corners_land_where_the_stratified_solver_predicts():
    import cv2

    from pipeline.physics import medium as md
    cfg = config.load(CONFIGS / "checkerboard.yaml")
    cfg["camera"].update(width=320, height=200, fx=1500.0, cx=159.5, cy=199.5, target=[0.2, 0.05, 0.03])
    cfg["render"]["supersample"] = 4  # 16 jittered rays per pixel: sampling noise << 0.1 px
    res = render.render(cfg, progress=False)
    img = res["rgb"][..., 1].astype(np.float32)
    cam = res["camera"]
    bg = cfg["render"]["background"]
    graded = sc.tank_scene(cfg, liquid=md.liquid_from_config(cfg), extra_points=np.array([cam.center]))
    flat = sc.tank_scene(cfg, liquid=md.homogeneous(1.333), extra_points=np.array([cam.center]))
    errs, shifts = [], []
    for zi in range(6, 11):  # rows seen through the graded liquid, below the surface line
        for xi in range(14, 27, 3):
            xz = np.array([bg["origin"][0] + xi * bg["square"], bg["origin"][1] + zi * bg["square"]])
            u = _predict_corner(graded, cam, xz, bg["plane_y"])
            assert u is not None and 8 < u[0] < 312 and 8 < u[1] < 192
            det = cv2.cornerSubPix(img, np.array([[u]], np.float32), (3, 3), (-1, -1),
                                   (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4))[0, 0]
            errs.append(np.hypot(*(det - u)))
            u_flat = _predict_corner(flat, cam, xz, bg["plane_y"])
            shifts.append(np.hypot(*(u_flat - u)))
    assert max(errs) < 0.1, errs
    # the test can tell: ignoring the gradient would misplace these corners by pixels
    assert max(shifts) > 2.0


def test_rendered_aruco_markers_give_back_the_camera_pose():
    from pipeline.measure import markers
    from pipeline.render import photo
    cfg = _cfg()
    cfg["render"].update(laser=False, supersample=1)
    cfg["markers"] = {"dictionary": "DICT_4X4_50", "size": 0.02, "items": [
        {"id": k, "center": [x, -cfg["tank"]["wall_thickness"], z]}
        for k, (x, z) in enumerate([(0.03, 0.10), (0.37, 0.10), (0.03, 0.012), (0.37, 0.012)])]}
    res = render.render(cfg, progress=False)
    cam = res["camera"]
    img8 = photo.to_srgb8(res["rgb"], exposure=10)
    rvec, tvec, rms = markers.pose_from_markers(img8, cam, markers.markers_from_config(cfg["markers"]),
                                                    "DICT_4X4_50")
    found = cam.with_pose(rvec, tvec)
    # corners located to ~0.3 px; the pitch is set by the 88 mm (~220 px) vertical spread of
    # 8 + 8 corners: sd ~ 0.3/220 * sqrt(2/8) = 7e-4 rad, so 3e-3 rad is ~4 sd; the centre
    # moves with the pitch by ~0.6 m * 7e-4 = 0.4 mm (sd), bound 2 mm
    assert np.linalg.norm(found.center - cam.center) < 2e-3
    assert np.abs(found.R - cam.R).max() < 3e-3
    assert rms < 0.5


@pytest.mark.parametrize("z_cam", [0.01, 0.03, 0.06])
def test_a_uniform_wall_seen_from_inside_the_graded_liquid_obeys_the_n2_law(z_cam):
    """A submerged camera looking out through the front glass at a uniform diffuse wall sees
    n(z_cam)^2 T_liquid->glass T_glass->air L_wall: basic radiance L/n^2 is what crosses the
    interfaces and the curved path unchanged (Fresnel aside)."""
    from pipeline.physics import medium as md
    cfg = _cfg(width=9, height=9, fx=4000.0, position=[0.2, 0.01, z_cam], target=[0.2, -1.0, z_cam])
    cfg["render"].update(laser=False)
    cfg["render"]["background"].update(type="wall", plane_y=-0.3, wall=0.01)
    res = render.render(cfg, progress=False)
    L = res["background"][4, 4]
    n_cam = md.liquid_from_config(cfg).index(np.array([[0.2, 0.01, z_cam]]))[0]
    ng = cfg["tank"]["glass_index"]
    # near-normal incidence (the ray sags by < 0.1 mm over 1 cm, so n at the face is n_cam to
    # ~1e-3 and the face Fresnel factors change by < 1e-6)
    T1 = 1 - 0.5 * sum(fresnel.fresnel(n_cam, ng, 1.0)[:2])
    T2 = 1 - 0.5 * sum(fresnel.fresnel(ng, 1.0, 1.0)[:2])
    attenuation = np.exp(-(cfg["medium"]["sigma_s"] + cfg["medium"]["sigma_a"]) * 0.01)  # 1 cm of liquid
    assert L == pytest.approx(n_cam**2 * T1 * T2 * attenuation * 0.01, rel=5e-3)


@pytest.mark.parametrize("count", [16, 17])
def test_laser_sub_rays_have_the_beams_centroid_and_spread_for_every_seed(count):
    # issue 17: 16 scrambled Sobol sub-rays put the centroid up to 0.07 sd off the central ray and
    # the spread up to 28 % off, so the beam's image sat a seed-dependent ~0.1 px off its central
    # ray in the camera SBC (draw 6), which an image-offset correction rendered with another seed
    # cannot predict; mirrored, moment-matched sub-rays have the beam's centroid and spread exactly
    laser = {"position": [-0.05, 0.05, 0.033], "direction": [1.0, 0.0, 0.2], "waist": 1.5e-3,
             "divergence": 1e-3, "power": 0.005, "wavelength": 5.32e-7}
    d = np.asarray(laser["direction"]) / np.linalg.norm(laser["direction"])
    u, v = ph._basis(d)
    for seed in range(6):
        pos, dirs, phase = ph.laser_rays(laser, count, seed, with_phase=True)
        assert pos.shape == (count, 3) and np.all((phase >= 0) & (phase < 1))
        off = pos - np.asarray(laser["position"])
        tilt = dirs / (dirs @ d)[:, None] - d
        for basis_vec in (u, v):
            a, b = off @ basis_vec, tilt @ basis_vec
            np.testing.assert_allclose([a.mean() / 0.75e-3, b.mean() / 0.5e-3], 0.0, atol=1e-9)
            np.testing.assert_allclose(np.sqrt(np.mean(a ** 2)), 0.75e-3, rtol=1e-9)  # waist / 2
            np.testing.assert_allclose(np.sqrt(np.mean(b ** 2)), 0.5e-3, rtol=2e-6)  # divergence / 2


def test_photon_spacing_default_keeps_the_beams_photons_per_metre():
    # up to 96 sub-rays the old 0.1 mm (such configs render as before); beyond, the beam's photons
    # per metre of 96 every 0.1 mm, at most the kernel's radius; a given spacing is kept
    r = {"sub_rays": 96, "kernel_radius": 5e-4, "photon_spacing": None}
    assert ph.photon_spacing(r) == 1e-4
    assert ph.photon_spacing({**r, "sub_rays": 4}) == 1e-4
    assert ph.photon_spacing({**r, "sub_rays": 384}) == pytest.approx(4e-4, rel=1e-12)
    assert ph.photon_spacing({**r, "sub_rays": 4096}) == 5e-4
    assert ph.photon_spacing({**r, "sub_rays": 4096, "kernel_radius": 5e-5}) == 1e-4
    assert ph.photon_spacing({**r, "photon_spacing": 3e-4}) == 3e-4
    default = config.load(CONFIGS / "bouncing_330.yaml")["render"]
    assert default["sub_rays"] == 512 and ph.photon_spacing(default) == 5e-4


#: The stretch of the default scene's 1280 x 800 image (fx 1500) where the sub-rays' spread sets
#: the beam's width and their sampling shows most (the first descent): columns 140-500, rows
#: 400-505, rendered alone by moving the principal point (the same pixels as the full image's).
CROP = (140, 400, 360, 105)


def _default_crop(seed: int, **render_settings) -> np.ndarray:
    cfg = config.load(CONFIGS / "bouncing_330.yaml")
    c0, r0, w, h = CROP
    cam = cfg["camera"]
    cam.update(width=w, height=h, cx=(cam["width"] - 1) / 2 - c0, cy=(cam["height"] - 1) / 2 - r0)
    cfg["render"].update(seed=seed, **render_settings)
    return render.render(cfg, progress=False)["beam"]


@pytest.mark.slow
def test_default_beam_core_noise_is_below_the_bar_and_matches_a_dense_bundle():
    # rrte bench render's bar (beam_core_rel_noise <= 1 %) on the crop, with the bench's seeds.
    # Measured 2026-12-22: the default (512 sub-rays every 0.5 mm) 0.0035 (seeds 1 / 101: 0.0019);
    # the old default (96 every 0.1 mm) 0.029, which this test fails
    a, b = _default_crop(0), _default_crop(100)
    assert render.beam_core_rel_noise(a, b) < 0.01
    # against a dense bundle (2048 sub-rays every 2 mm: the same photons per metre; it is 0.0023
    # rms over the core from 2048 every 0.1 mm, a 25 M-photon render too heavy for a test), each
    # render within the bar: measured 0.0040 / 0.0042 (seeds 1 / 101: 0.0033 / 0.0029); the old
    # default 0.041 / 0.016
    ref = _default_crop(7, sub_rays=2048, photon_spacing=2e-3)
    core = render.beam_core(ref)
    assert core.sum() > 400  # the beam's core is in the crop (572 px)
    for img in (a, b):
        rel = (img - ref)[core] / ref[core]
        assert np.sqrt(np.mean(rel ** 2)) < 0.01

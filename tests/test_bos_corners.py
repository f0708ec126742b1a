"""What limits the BOS bench's corners (docs/renderer.md): cornerSubPix's pixel-phase error on
sharp edges, and the sampling noise of the edge pixels' rays."""

import numpy as np
import pytest
from scipy.special import ndtr

from pipeline.render import bos
from pipeline.render import pixels as px


def _square_wave(a: np.ndarray, sq: float, sigma: float) -> np.ndarray:
    """+1 on [0, sq), -1 on [sq, 2 sq), ... convolved with N(0, sigma^2): exact, by erf."""
    n0 = np.floor(a / sq)
    out = np.zeros_like(a)
    for dn in range(-2, 3):
        n = n0 + dn
        out += np.where(n % 2 == 0, 1.0, -1.0) * (ndtr((a - n * sq) / sigma) - ndtr((a - (n + 1) * sq) / sigma))
    return out


def _filtered_board(sigma: float, seed: int, H: int = 160, W: int = 240, sq: float = 26.3):
    """A hard checkerboard turned by a small angle, filtered exactly by a Gaussian of ``sigma`` px
    (the Gaussian is separable in the board's own axes too), and its inner corners (px)."""
    rng = np.random.default_rng(seed)
    ang, off = rng.uniform(0.02, 0.1), rng.uniform(0, sq, 2)
    v, u = np.mgrid[0:H, 0:W].astype(float)
    ca, sa = np.cos(ang), np.sin(ang)
    a, b = ca * (u - off[0]) + sa * (v - off[1]), -sa * (u - off[0]) + ca * (v - off[1])
    img = 0.5 + 0.5 * _square_wave(a, sq, sigma) * _square_wave(b, sq, sigma)
    i, j = (g.ravel() * sq for g in np.mgrid[-12:12, -12:12])
    x, y = ca * i - sa * j + off[0], sa * i + ca * j + off[1]
    keep = (12 <= x) & (x < W - 12) & (12 <= y) & (y < H - 12)
    return img, np.column_stack([x[keep], y[keep]])


def _detector(sigma: float, blur: float) -> tuple[float, float]:
    """cornerSubPix's rms error (px) on exactly filtered boards, and its x error's correlation
    with sin(2 pi x phase) (the corner's place in its pixel)."""
    err, phase = [], []
    for seed in range(4):
        img, exact = _filtered_board(sigma, seed)
        err.append(bos.corner_offsets(img, exact, blur=blur))
        phase.append(exact - np.round(exact))
    e, f = np.concatenate(err), np.concatenate(phase)
    corr = np.corrcoef(np.sin(2 * np.pi * f[:, 0]), e[:, 0])[0, 1]
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1)))), float(corr)


def test_corner_detector_aliases_on_sharp_edges_unless_smoothed_first():
    """No renderer, no rays: exactly filtered boards. With Mitsuba's sigma = 0.5 px, cornerSubPix
    on the image as it is is off by ~0.045 px rms, a function of where the corner falls in its
    pixel (aliasing: the error follows sin(2 pi phase)), which alone nearly spends the bench's
    0.05 px; the bench's detector (smoothed by DETECT_BLUR first) ~0.02, and so does a wider
    filter (sigma 1.0) as it is."""
    raw, corr = _detector(0.5, 0.0)
    assert 0.04 < raw < 0.05 and corr > 0.8
    smoothed, _ = _detector(0.5, bos.DETECT_BLUR)
    assert smoothed < 0.024
    wide, _ = _detector(1.0, 0.0)
    assert wide < 0.024


@pytest.mark.parametrize("k", [4, 8, 12, 16])
def test_samples_are_multi_jittered_and_independent_between_pixels(k):
    """Each axis's k^2 strata hold one sample each (so a near-axial edge, the BOS board's, is
    integrated k times better than by k x k jittered strata), as do the k x k cells; and up to
    k = 16 no two pixels share a sample's jitter (before, pixel i's samples 64.. reused pixel
    i + 1's: k <= 8 was assumed)."""
    n = k * k
    s = [px.sample_offsets(k, "box", seed=3, index=i) + 0.5 for i in range(2)]
    for o in s:
        assert sorted(np.floor(o[:, 0] * n).astype(int)) == list(range(n))
        assert sorted(np.floor(o[:, 1] * n).astype(int)) == list(range(n))
        assert len({(a, b) for a, b in np.floor(o * k).astype(int)}) == n
    jit = [np.round(np.mod(o[:, 0] * n, 1.0), 12) for o in s]
    assert not set(jit[0]) & set(jit[1])
    with pytest.raises(ValueError):
        px.sample_offsets(17)


@pytest.mark.parametrize("max_angle, ratio", [(0.03, 0.5), (0.1, 0.7)])
def test_multi_jittered_samples_integrate_near_axial_edges_better(max_angle, ratio):
    """A straight edge within ``max_angle`` rad of an axis across the box pixel: the covered
    fraction's rms error with 8 x 8 samples against that of 8 x 8 plain jittered cells (measured:
    0.0077 vs 0.0185 within 0.03 rad, 0.0107 vs 0.0187 within 0.1 rad)."""
    rng = np.random.default_rng(2)
    g = (np.arange(800) + 0.5) / 800 - 0.5
    errs, jit = [], []
    k = 8
    for index in range(400):
        ang, off = rng.uniform(-max_angle, max_angle), rng.uniform(-0.4, 0.4)
        nrm = np.array([np.cos(ang), np.sin(ang)])
        exact = float(np.mean((g[:, None] * nrm[0] + g[None, :] * nrm[1]) < off))  # fine grid
        s = px.sample_offsets(k, "box", seed=5, index=index)
        errs.append(np.mean(s @ nrm < off) - exact)
        cells = (np.indices((k, k)).reshape(2, -1).T + rng.uniform(size=(k * k, 2))) / k - 0.5
        jit.append(np.mean(cells @ nrm < off) - exact)
    rms, rms_jit = np.sqrt(np.mean(np.square(errs))), np.sqrt(np.mean(np.square(jit)))
    assert rms < ratio * rms_jit, (rms, rms_jit)
    assert abs(np.mean(errs)) < 3 * rms / np.sqrt(len(errs))  # unbiased


def test_bench_settings_put_a_water_crops_corners_on_the_ray_map():
    """The bench's anti-aliasing and detector on a 240 x 160 crop of the BOS scene in water
    (45 corners): within 0.035 px rms of the exact ray map (measured 0.023; with plain jittered
    8 x 8 edge rays and cornerSubPix on the raw image 0.051, of which 0.044 the detector's
    aliasing, 0.026 the rays)."""
    cfg = bos.bos_config(water=True, width=240, height=160, rays_per_px=bos.BENCH_RAYS,
                         edge_rays_per_px=bos.BENCH_EDGE_RAYS, pixel_filter=bos.BENCH_FILTER, sigma=bos.BENCH_SIGMA)
    out = bos.run_scene(cfg)
    assert out["corners"] >= 40
    assert out["corner_rms_px_vs_raymap"] < 0.035


def test_gaussian_sigma_sets_the_samples_spread_and_the_edge_reach():
    s = np.concatenate([px.sample_offsets(8, "gaussian", seed=1, index=i, sigma=0.7) for i in range(50)])
    assert abs(s.std() - 0.7) < 0.03
    assert abs(np.concatenate([px.sample_offsets(8, "gaussian", seed=1, index=i) for i in range(50)]).std()
               - px.GAUSSIAN_SIGMA) < 0.02
    assert [px.filter_reach(f, g) for f, g in [("box", 0.5), ("tent", 0.5), ("gaussian", 0.5), ("gaussian", 0.7),
                                                ("gaussian", 1.0)]] == [1, 2, 2, 3, 4]

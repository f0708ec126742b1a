"""Camera pixels to world rays in Numba: sub-pixel sample positions, the pixel filter, the lens.

A pixel's value is the integral of the image irradiance against a pixel filter f centred on it
(``box``: the pixel's square, a sensor with a full fill factor; ``tent``: the separable triangle
of half-width 1 px; ``gaussian``: sigma = ``render.pixel_filter_sigma``, 0.5 px by default as in
Mitsuba 3, about a real lens's blur plus the pixel). A hard-edged scene filtered by the box
keeps edges one pixel sharp, and sub-pixel corner detectors (OpenCV's ``cornerSubPix``) are then biased by up to
~0.1 px depending on where the edge falls in the pixel, however many rays are traced (measured:
0.068 px rms at 64 rays/px on the BOS board); the Gaussian's smooth edges remove that bias. With ``n`` camera rays per pixel we estimate it by filter
importance sampling (Ernst et al., "Filter importance sampling", 2006): the sample offsets are
drawn from f itself, so every sample weighs 1/n and a pixel needs no neighbours' samples (the
tiles of :mod:`pipeline.render.render` stay independent).

The offsets are correlated multi-jittered (Kensler, "Correlated multi-jittered sampling",
Pixar 2013): the filter's domain is cut into k x k cells of equal mass (k = ``render.supersample``),
one sample in each, and each cell's sub-cell is chosen by two permutations (one of the rows,
shared by the columns, and one of the columns) so that the samples' x also fill k^2 strata of
equal mass, one each, and so do their y; the rest is a uniform jitter, from a hash of (seed,
pixel index, sample) (SplitMix64). The estimate stays unbiased. A near-axial edge (the BOS
board's, any rectified target's) is then integrated like k^2 stratified samples in one
dimension, not k: on the BOS crop the corners' sampling noise at 8 x 8 rays on the edges halved
(0.0255 -> 0.0122 px rms, Gaussian sigma 0.5, docs/renderer.md). The errors of neighbouring
pixels are independent, so corner detectors average them down instead of inheriting the
fixed-pattern bias of a regular grid (the ±0.15 px corner aliasing of issue 14). A sample
depends only on its pixel, not on the thread or tile that computes it, so an image is the same
for any number of threads. One ray per pixel is the pixel centre. (R2 low-discrepancy points
with a per-pixel shift were tried and are worse on random edges at 16 samples: 0.064 vs 0.053
rms of the covered fraction.)

The Gaussian's sigma (``render.pixel_filter_sigma``, default 0.5 px) sets how band-limited the
image is: OpenCV's ``cornerSubPix`` on an exactly filtered hard checkerboard is off by 0.045 px
rms at 0.5 (an aliasing error that follows where the corner falls in its pixel), 0.028 at 0.7,
0.018 at 1.0 (``tests/test_bos_corners.py``).

The lens: :func:`pipeline.optics.camera.distort_point` (OpenCV's model) inverted by Newton's
method, so the rays equal :meth:`pipeline.optics.camera.Camera.pixel_rays`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..optics import camera as cammod

FILTERS = {"box": 0, "tent": 1, "gaussian": 2}
BOX, TENT, GAUSSIAN = 0, 1, 2
GAUSSIAN_SIGMA = 0.5  # px (Mitsuba 3's default reconstruction filter; render.pixel_filter_sigma)
MAX_K = 16  # samples per axis (render.edge_supersample's maximum)


@njit(cache=True, inline="always")
def _mix(z):
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


@njit(cache=True, inline="always")
def pixel_shift(seed, index):
    """Two uniforms in [0, 1) of (seed, pixel index): SplitMix64 of a combined key."""
    z = _mix(np.uint64(seed) * np.uint64(0x9E3779B97F4A7C15) + np.uint64(index) * np.uint64(0xD1B54A32D192ED03)
             + np.uint64(1))
    z2 = _mix(z + np.uint64(0x9E3779B97F4A7C15))
    return (z >> np.uint64(11)) * (1.0 / 9007199254740992.0), (z2 >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@njit(cache=True, inline="always")
def _tent_inverse(u):
    """Inverse CDF of the triangle filter on [-1, 1]."""
    return math.sqrt(2.0 * u) - 1.0 if u < 0.5 else 1.0 - math.sqrt(2.0 - 2.0 * u)


_NA = (-3.969683028665376e+01, 2.209460984245205e+02, -2.759285104469687e+02, 1.383577518672690e+02,
       -3.066479806614716e+01, 2.506628277459239e+00)
_NB = (-5.447609879822406e+01, 1.615858368580409e+02, -1.556989798598866e+02, 6.680131188771972e+01,
       -1.328068155288572e+01)
_NC = (-7.784894002430293e-03, -3.223964580411365e-01, -2.400758277161838e+00, -2.549732539343734e+00,
       4.374664141464968e+00, 2.938163982698783e+00)
_ND = (7.784695709041462e-03, 3.224671290700398e-01, 2.445134137142996e+00, 3.754408661907416e+00)


@njit(cache=True, inline="always")
def _normal_inverse(u):
    """Inverse standard normal CDF (Acklam's rational approximation, relative error < 1.2e-9)."""
    u = min(max(u, 1e-300), 1.0 - 1e-16)
    if u < 0.02425 or u > 1.0 - 0.02425:
        q = math.sqrt(-2.0 * math.log(u if u < 0.5 else 1.0 - u))
        x = ((((((_NC[0] * q + _NC[1]) * q + _NC[2]) * q + _NC[3]) * q + _NC[4]) * q + _NC[5])
             / ((((_ND[0] * q + _ND[1]) * q + _ND[2]) * q + _ND[3]) * q + 1.0))
        return x if u < 0.5 else -x
    q = u - 0.5
    r = q * q
    return (((((_NA[0] * r + _NA[1]) * r + _NA[2]) * r + _NA[3]) * r + _NA[4]) * r + _NA[5]) * q / \
        (((((_NB[0] * r + _NB[1]) * r + _NB[2]) * r + _NB[3]) * r + _NB[4]) * r + 1.0)


#: keys of a pixel's hashes: its samples' jitter (j < 256, k <= 16) and its two permutations
_KEYS_PER_PIXEL = 1024


@njit(cache=True, inline="always")
def _rank(seed, index, salt, i, k):
    """Position of ``i`` in a random permutation of 0..k-1 of (seed, pixel index, salt): the rank of
    its hash among the k hashes (stateless, so a sample needs no per-pixel table)."""
    base = index * _KEYS_PER_PIXEL + 256 * salt
    hi, _ = pixel_shift(seed, base + i)
    r = 0
    for q in range(k):
        hq, _ = pixel_shift(seed, base + q)
        if hq < hi or (hq == hi and q < i):
            r += 1
    return r


@njit(cache=True, inline="always")
def sample_offset(j, k, seed, index, filt, sigma):
    """Offset (px) from the pixel centre of sample ``j`` of pixel ``index``'s k x k correlated
    multi-jittered samples (module docstring), drawn from the filter ``filt`` (``sigma``: the
    Gaussian's, px); k = 1 is the centre."""
    if k == 1:
        return 0.0, 0.0
    ci, rj = j % k, j // k
    jx, jy = pixel_shift(seed, index * _KEYS_PER_PIXEL + j)
    # column ci's k samples fill its k sub-columns in the order of one permutation of the rows,
    # row rj's its k sub-rows in that of one of the columns: k^2 strata in x and in y
    ux = (ci + (_rank(seed, index, 1, rj, k) + jx) / k) / k
    uy = (rj + (_rank(seed, index, 2, ci, k) + jy) / k) / k
    if filt == TENT:
        return _tent_inverse(ux), _tent_inverse(uy)
    if filt == GAUSSIAN:  # separable, so each axis keeps its k^2 strata (board edges are near-axial)
        return sigma * _normal_inverse(ux), sigma * _normal_inverse(uy)
    return ux - 0.5, uy - 0.5


@njit(cache=True, error_model="numpy")
def undistort(u, v, k, tilt, fx, fy, cx, cy, has_dist):
    """Normalised image point (x, y) that the lens sends to pixel (u, v) (Newton, to 1e-12 px)."""
    x, y = (u - cx) / fx, (v - cy) / fy
    if not has_dist:
        return x, y
    h = 1e-7
    for _ in range(50):
        pu, pv = cammod.distort_point(x, y, k, tilt, fx, fy, cx, cy)
        ru, rv = pu - u, pv - v
        if abs(ru) < 1e-12 and abs(rv) < 1e-12:
            break
        au, av = cammod.distort_point(x + h, y, k, tilt, fx, fy, cx, cy)
        bu, bv = cammod.distort_point(x, y + h, k, tilt, fx, fy, cx, cy)
        j00, j10 = (au - pu) / h, (av - pv) / h
        j01, j11 = (bu - pu) / h, (bv - pv) / h
        det = j00 * j11 - j01 * j10
        if det == 0.0:
            break
        x -= (j11 * ru - j01 * rv) / det
        y -= (-j10 * ru + j00 * rv) / det
    return x, y


@njit(cache=True, inline="always", error_model="numpy")
def pixel_direction(u, v, lens, k, tilt, Rm, out):
    """Unit world direction of the camera ray through pixel (u, v) (as seen, distorted) into
    ``out``; ``lens`` = (fx, fy, cx, cy, has_dist), ``Rm`` the world->camera rotation."""
    x, y = undistort(u, v, k, tilt, lens[0], lens[1], lens[2], lens[3], lens[4] != 0.0)
    inv = 1.0 / math.sqrt(x * x + y * y + 1.0)
    for a in range(3):
        out[a] = (Rm[0, a] * x + Rm[1, a] * y + Rm[2, a]) * inv


def lens_params(cam: cammod.Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(lens, k, tilt, R) of a camera, as :func:`pixel_direction` takes them."""
    k, tilt = cammod.lens_arrays(cam.dist)
    lens = np.array([cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2], float(np.any(k != 0.0))])
    return lens, k, tilt, np.ascontiguousarray(cam.R)


@njit(cache=True, error_model="numpy")
def _directions(pix, lens, k, tilt, Rm, out):
    for i in range(pix.shape[0]):
        pixel_direction(pix[i, 0], pix[i, 1], lens, k, tilt, Rm, out[i])


def pixel_directions(cam: cammod.Camera, pixels: np.ndarray) -> np.ndarray:
    """World directions (N, 3) of the camera rays through ``pixels`` (N, 2), by the Numba path."""
    pix = np.ascontiguousarray(np.asarray(pixels, float).reshape(-1, 2))
    out = np.empty((len(pix), 3))
    _directions(pix, *lens_params(cam), out)
    return out


@njit(cache=True)
def _offsets(k, filt, seed, index, sigma, out):
    for j in range(k * k):
        out[j, 0], out[j, 1] = sample_offset(j, k, seed, index, filt, sigma)


def sample_offsets(k: int, filt: str = "box", seed: int = 0, index: int = 0,
                   sigma: float = GAUSSIAN_SIGMA) -> np.ndarray:
    """The k x k sub-pixel offsets (px) the renderer uses for pixel ``index`` (for tests, plots)."""
    if not 1 <= k <= MAX_K:
        raise ValueError(f"k = {k}: 1 to {MAX_K} samples per axis")
    out = np.empty((k * k, 2))
    _offsets(k, FILTERS[filt], seed, index, float(sigma), out)
    return out


def filter_reach(pixel_filter: str, sigma: float = GAUSSIAN_SIGMA) -> int:
    """Pixels (Chebyshev) beyond which an edge does not change a pixel: the box's 1, the tent's
    2, the Gaussian's ceil(3.72 sigma) (mass beyond it < 1e-4), at least 2."""
    if pixel_filter == "box":
        return 1
    if pixel_filter == "tent":
        return 2
    return max(2, int(math.ceil(3.72 * sigma)))

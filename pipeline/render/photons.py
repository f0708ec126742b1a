"""Photons from the laser, for non-linear photon mapping (DESIGN.md "Rendering").

Two kinds of photons, both stored where light scatters in the liquid, each with the power it
scatters (W), its position and its incoming direction:

* first-scatter photons, deposited deterministically along the traced laser beam: the beam is a
  bundle of sub-rays sampling its Gaussian waist and divergence (scrambled Sobol' points), each
  traced with every Fresnel branch; along a branch of flux Phi(s) a photon every ds carries
  sigma_s Phi(s) ds. This is the low-noise single-scattering mode.
* random-walk photons for the higher orders: photons leave the laser, refract and reflect with
  Fresnel probabilities (Russian roulette on R), fly exponentially distributed optical depths in
  the liquid and scatter with the Henyey-Greenstein phase function, or are absorbed with
  probability sigma_a/sigma_t. A photon is stored at its second and later scattering events
  (the first order is already carried, noise-free, by the deposited photons).

Either way the density of stored power is sigma_s times the fluence, so the beam radiance
estimate of the seed, L = sum_j K(d_j) DeltaPhi_j P(omega_j, omega) tau_j / n(u_j)^2, needs no
further factors (``pipeline.render.render`` gathers it). :class:`PhotonGrid` sorts photons into cells for
that gather.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numba as nb
import numpy as np
from numba import njit
from scipy.stats import norm, qmc

from ..optics import tracer as tr
from ..optics.scene import LIQUID, Scene


@dataclass
class Photons:
    """Stored photons: position (N,3), incoming direction (N,3), scattered power (N,), W."""

    position: np.ndarray
    direction: np.ndarray
    power: np.ndarray

    def __len__(self) -> int:
        return len(self.power)

    @staticmethod
    def concat(parts: list["Photons"]) -> "Photons":
        parts = [p for p in parts if len(p)]
        if not parts:
            return Photons(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
        return Photons(np.concatenate([p.position for p in parts]), np.concatenate([p.direction for p in parts]),
                       np.concatenate([p.power for p in parts]))


#: The beam's first-scatter photons per metre of its length when ``render.photon_spacing`` is
#: left out: those of 96 sub-rays every 0.1 mm (the defaults until 2026-12-22).
PHOTONS_PER_M = 96 / 1e-4


def photon_spacing(render: dict) -> float:
    """The arc length (m) between first-scatter photons along each sub-ray.

    ``render.photon_spacing`` if given; else 0.1 mm for up to 96 sub-rays (so that such configs
    render as they did before the default grew to 512) and, beyond, the spacing that keeps the
    beam's photons per metre at :data:`PHOTONS_PER_M`, at most ``render.kernel_radius``. The
    sub-rays' photons are staggered (:func:`laser_rays`' phase), so a gather sees the beam's
    photons spread along it whatever each sub-ray's spacing: 512 sub-rays every 0.5 mm cost the
    gather about what 96 every 0.1 mm did, with a tenth of the beam core's noise
    (docs/renderer.md, "The laser's sub-rays and the beam-core noise").

    Parameters
    ----------
    render : dict
        The config's ``render`` section (``sub_rays``, ``kernel_radius``, ``photon_spacing``).

    Returns
    -------
    float
        The spacing, m.
    """
    given = render.get("photon_spacing")
    if given is not None:
        return float(given)
    per_ray = int(render["sub_rays"]) / PHOTONS_PER_M
    return max(1e-4, min(float(render["kernel_radius"]), per_ray))


def _basis(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = d / np.linalg.norm(d)
    a = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(d, a)
    u /= np.linalg.norm(u)
    return u, np.cross(d, u)


def laser_rays(laser: dict, count: int, seed: int = 0, qmc_points: bool = True,
               with_phase: bool = False):
    """Sample ``count`` rays of a Gaussian laser beam (positions over the waist, directions over
    the divergence), each carrying power ``laser['power'] / count``.

    The 1/e^2 intensity radius ``waist`` is two standard deviations of the transverse position
    distribution; likewise the 1/e^2 half-angle ``divergence`` for the direction. With
    ``with_phase`` also return a fifth stratified coordinate in [0, 1) per ray (used to stagger
    the photons along the sub-rays, so that their spacing does not alias with the kernel).

    With ``qmc_points`` (the renderer's sub-rays) the rays come in mirrored pairs (the offsets of
    one ray negated in the other; the central ray added when ``count`` is odd), scaled so that
    each offset's mean square is exactly the beam's: the sub-rays' centroid is the central ray and
    their spread the beam's, whatever the seed. Sixteen scrambled Sobol points alone put the
    centroid up to 0.07 standard deviations off and the spread up to 28 % off (issue 17): the
    beam's image then sits a seed-dependent +-0.1 px off its central ray (camera_sbc draw 6),
    which the image-offset correction, rendered with another seed, cannot predict.
    """
    origin = np.asarray(laser["position"], float)
    d = np.asarray(laser["direction"], float)
    d = d / np.linalg.norm(d)
    u, v = _basis(d)
    if qmc_points:
        half = int(count) // 2
        with warnings.catch_warnings():  # any count is fine; powers of 2 are merely better balanced
            warnings.simplefilter("ignore", UserWarning)
            z = qmc.Sobol(5, scramble=True, seed=seed).random(max(half, 1))[:half]
        g = norm.ppf(np.clip(z[:, :4], 1e-12, 1 - 1e-12))
        odd = [np.zeros((1, 4))] if count % 2 else []
        g = np.vstack([g, -g, *odd])
        rms = np.sqrt(np.mean(g ** 2, axis=0))
        g = g / np.where(rms > 0, rms, 1.0)
        # the mirror's photons staggered half a spacing from its twin's
        phase = np.concatenate([z[:, 4], (z[:, 4] + 0.5) % 1.0, *([np.array([0.5])] if count % 2 else [])])
    else:
        z = np.random.default_rng(seed).random((count, 5))
        g = norm.ppf(np.clip(z[:, :4], 1e-12, 1 - 1e-12))
        phase = z[:, 4]
    sw, sa = laser["waist"] / 2.0, laser["divergence"] / 2.0
    pos = origin + sw * (g[:, :1] * u + g[:, 1:2] * v)
    dirs = d + sa * (g[:, 2:3] * u + g[:, 3:4] * v)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    if with_phase:
        return pos, dirs, phase
    return pos, dirs


def hermite(p0, p1, t0, t1, u):
    """Cubic Hermite point between p0 and p1 with tangents t0, t1 (scaled to the interval)."""
    u = np.asarray(u)[..., None]
    h00 = 2 * u**3 - 3 * u**2 + 1
    h10 = u**3 - 2 * u**2 + u
    h01 = -2 * u**3 + 3 * u**2
    h11 = u**3 - u**2
    return h00 * p0 + h10 * t0 + h01 * p1 + h11 * t1


def in_liquid(scene: Scene, pts: np.ndarray, tol: float = 1e-12) -> np.ndarray:
    """Which points lie in the liquid box."""
    b = scene.boxes[LIQUID]
    return ((pts[:, 0] >= b[0] - tol) & (pts[:, 0] <= b[1] + tol) & (pts[:, 1] >= b[2] - tol)
            & (pts[:, 1] <= b[3] + tol) & (pts[:, 2] >= b[4] - tol) & (pts[:, 2] <= b[5] + tol))


def deposit_along(path: tr.Path, scene: Scene, flux: float, spacing: float, offset: float = 0.5) -> Photons:
    """First-scatter photons along one traced branch, one per ``spacing`` of arc length in the liquid.

    ``flux`` is the power the branch started with (before its own Fresnel weight); the photon at
    arc length s carries sigma_s * flux * weight * exp(-optical depth(s)) * ds.
    """
    sigma_s = scene.media[scene.box_medium[LIQUID]].sigma_s
    P, D, s = path.points, path.directions, path.s
    if len(P) < 2 or sigma_s <= 0:
        return Photons.concat([])
    mid = hermite(P[:-1], P[1:], D[:-1] * np.diff(s)[:, None], D[1:] * np.diff(s)[:, None], 0.5)
    seg = np.flatnonzero(in_liquid(scene, mid) & (np.diff(s) > 0))
    if len(seg) == 0:
        return Photons.concat([])
    # sample arc lengths on the global grid (k + offset) * spacing so that sub-rays line up; all
    # segments at once (a loop over them cost ~80 % of a photon build: ~6000 segments per sub-ray)
    s0, s1 = s[seg], s[seg + 1]
    k0 = np.ceil(s0 / spacing - offset).astype(np.int64)
    k1 = np.floor(s1 / spacing - offset).astype(np.int64)
    cnt = np.maximum(k1 - k0 + 1, 0)
    if not cnt.sum():
        return Photons.concat([])
    j = np.repeat(np.arange(len(seg)), cnt)  # the segment of each photon
    first = np.repeat(np.cumsum(cnt) - cnt, cnt)
    sk = (k0[j] + (np.arange(len(j)) - first) + offset) * spacing
    i = seg[j]
    ds = s[i + 1] - s[i]
    u = (sk - s[i]) / ds
    pos = hermite(P[i], P[i + 1], D[i] * ds[:, None], D[i + 1] * ds[:, None], u)
    dd = D[i] * (1 - u)[:, None] + D[i + 1] * u[:, None]
    dirs = dd / np.linalg.norm(dd, axis=1, keepdims=True)
    tau = path.optical_depth[i] + (path.optical_depth[i + 1] - path.optical_depth[i]) * u
    pw = sigma_s * flux * path.weight[i + 1] * np.exp(-tau) * spacing
    return Photons(pos, dirs, pw)


def first_scatter_photons(cfg: dict, scene: Scene, settings: tr.TraceSettings, sub_rays: int,
                          spacing: float, seed: int = 0, progress=None) -> tuple[Photons, list]:
    """Deterministic first-scatter photons of the whole laser beam; also return the branches."""
    power = cfg["laser"]["power"]
    origins, dirs, phase = laser_rays(cfg["laser"], sub_rays, seed, with_phase=True)
    parts, branches = [], []
    for k in range(sub_rays):
        paths = tr.trace_branches(scene, origins[k], dirs[k], settings)
        branches.append(paths)
        for p in paths:
            parts.append(deposit_along(p, scene, power / sub_rays, spacing, offset=phase[k]))
        if progress is not None:
            progress.update(1)
    return Photons.concat(parts), branches


# --------------------------------------------------------------------------- random walk


@njit(cache=True, error_model="numpy")
def _sample_hg(d, g, u1, u2):
    """Henyey-Greenstein direction around unit d (inverse CDF of cos theta; Pharr et al., pbrt)."""
    if abs(g) < 1e-6:
        ct = 1.0 - 2.0 * u1
    else:
        sq = (1.0 - g * g) / (1.0 + g - 2.0 * g * u1)
        ct = (1.0 + g * g - sq * sq) / (2.0 * g)
    ct = min(1.0, max(-1.0, ct))
    st = math.sqrt(max(0.0, 1.0 - ct * ct))
    phi = 2.0 * math.pi * u2
    if abs(d[2]) < 0.9:
        ax, ay, az = 0.0, 0.0, 1.0
    else:
        ax, ay, az = 1.0, 0.0, 0.0
    ux, uy, uz = d[1] * az - d[2] * ay, d[2] * ax - d[0] * az, d[0] * ay - d[1] * ax
    un = math.sqrt(ux * ux + uy * uy + uz * uz)
    ux, uy, uz = ux / un, uy / un, uz / un
    vx, vy, vz = d[1] * uz - d[2] * uy, d[2] * ux - d[0] * uz, d[0] * uy - d[1] * ux
    c, sn = st * math.cos(phi), st * math.sin(phi)
    out = np.empty(3)
    out[0] = ct * d[0] + c * ux + sn * vx
    out[1] = ct * d[1] + c * uy + sn * vy
    out[2] = ct * d[2] + c * uz + sn * vz
    return out


@njit(cache=True, parallel=True, error_model="numpy")
def _random_walk(origins, dirs, power, boxes, box_med, kinds, pars, tab, off, sigt, albedo, hg_g,
                 opts, seed, max_orders, store, nstored, escaped, absorbed):
    n = origins.shape[0]
    for i in nb.prange(n):
        pos = np.empty((1, 3))
        dd = np.empty((1, 3))
        b0, b1, b2, b3, b4 = np.empty(1), np.empty(1), np.empty(1), np.empty(1), np.empty(1)
        ev = np.empty((max(int(opts[tr.O_MAXEV]), 1), tr.EV_FIELDS))
        rng = np.empty(1, np.uint64)
        rng[0] = np.uint64(seed) * np.uint64(0x100000001B3) + np.uint64(i) * np.uint64(0x9E3779B97F4A7C15)
        o = opts.copy()
        x = origins[i].copy()
        d = dirs[i].copy()
        region = -1
        order = 0
        k = 0
        escaped[i] = 0.0
        absorbed[i] = 0.0
        while True:
            o[tr.O_TAUMAX] = -math.log(max(tr._splitmix(rng), 1e-300))
            st, npts, nev, region, steps = tr.trace_one(x, d, region, 1.0, 0.0, 0.0, 0.0, boxes, box_med,
                                                        kinds, pars, tab, off, sigt, o, rng, pos, dd,
                                                        b0, b1, b2, b3, b4, ev)
            if st != tr.MAX_DEPTH:
                if st == tr.LEFT_WORLD:
                    escaped[i] = power[i]
                break
            for a in range(3):
                x[a] = pos[0, a]
                d[a] = dd[0, a]
            if tr._splitmix(rng) >= albedo:
                absorbed[i] = power[i]
                break
            order += 1
            if order >= 2 and k < max_orders:
                for a in range(3):
                    store[i, k, a] = x[a]
                    store[i, k, 3 + a] = d[a]
                store[i, k, 6] = power[i]
                k += 1
            if order > max_orders:
                absorbed[i] = power[i]  # terminated by the order cap: counted as lost, and reported
                break
            d = _sample_hg(d, hg_g, tr._splitmix(rng), tr._splitmix(rng))
        nstored[i] = k


def random_walk_photons(cfg: dict, scene: Scene, count: int, seed: int = 1, max_orders: int = 12,
                        max_length: float = 20.0) -> tuple[Photons, dict]:
    """Multiple-scattering photons (orders >= 2) from ``count`` random walks from the laser.

    Returns the photons and the energy balance of the walks: emitted, escaped (left the world),
    absorbed (in the liquid, or stopped by the order cap) and the fraction stopped by the cap.
    """
    liquid = scene.media[scene.box_medium[LIQUID]]
    sig_t = liquid.sigma_s + liquid.sigma_a
    albedo = liquid.sigma_s / sig_t if sig_t > 0 else 0.0
    origins, dirs = laser_rays(cfg["laser"], count, seed, qmc_points=False)
    power = np.full(count, cfg["laser"]["power"] / count)
    settings = tr.TraceSettings(method="dp45", rtol=1e-7, atol=1e-10, max_length=max_length,
                                max_events=1000, policy="random", frac_s=cfg["laser"]["polarization_s"])
    boxes, box_med, kinds, pars, tab, off, sigt = scene.packed()
    store = np.zeros((count, max_orders, 7))
    nstored = np.zeros(count, np.int64)
    escaped = np.zeros(count)
    absorbed = np.zeros(count)
    _random_walk(origins, dirs, power, boxes, box_med, kinds, pars, tab, off, sigt, albedo, liquid.hg_g,
                 settings.options(False), seed, max_orders, store, nstored, escaped, absorbed)
    mask = np.arange(max_orders)[None, :] < nstored[:, None]
    flat = store[mask]
    balance = dict(emitted=float(power.sum()), escaped=float(escaped.sum()), absorbed=float(absorbed.sum()),
                   stored=int(mask.sum()))
    return Photons(flat[:, :3].copy(), flat[:, 3:6].copy(), flat[:, 6].copy()), balance


# --------------------------------------------------------------------------- the photon grid


@dataclass
class PhotonGrid:
    """Photons sorted into cubic cells (CSR layout) for the gather along camera rays."""

    origin: np.ndarray
    cell: float
    shape: np.ndarray
    start: np.ndarray
    position: np.ndarray
    direction: np.ndarray
    power: np.ndarray

    @staticmethod
    def build(ph: Photons, radius: float, max_cells: int = 30_000_000) -> "PhotonGrid":
        """Cells of size 2 * radius over the photons' bounding box (coarser if it would exceed
        ``max_cells``)."""
        if len(ph) == 0:
            z3 = np.zeros((0, 3))
            return PhotonGrid(np.zeros(3), 1.0, np.ones(3, np.int64), np.zeros(2, np.int64), z3, z3, np.zeros(0))
        lo = ph.position.min(0) - radius
        hi = ph.position.max(0) + radius
        cell = 2.0 * radius
        shape = np.maximum(np.ceil((hi - lo) / cell).astype(np.int64), 1)
        while np.prod(shape) > max_cells:
            cell *= 1.5
            shape = np.maximum(np.ceil((hi - lo) / cell).astype(np.int64), 1)
        ijk = np.clip(((ph.position - lo) / cell).astype(np.int64), 0, shape - 1)
        lin = (ijk[:, 0] * shape[1] + ijk[:, 1]) * shape[2] + ijk[:, 2]
        order = np.argsort(lin, kind="stable")
        counts = np.bincount(lin, minlength=int(np.prod(shape)))
        start = np.zeros(len(counts) + 1, np.int64)
        np.cumsum(counts, out=start[1:])
        return PhotonGrid(lo, cell, shape, start, np.ascontiguousarray(ph.position[order]),
                          np.ascontiguousarray(ph.direction[order]), np.ascontiguousarray(ph.power[order]))

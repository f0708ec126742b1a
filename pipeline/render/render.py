"""``rrte simulate``: render a laser-through-sugar scene by non-linear photon mapping.

Light transport follows the seed (DESIGN.md "Physics"): photons from the laser travel on curved
paths (``pipeline.render.photons``); camera rays, traced backwards through the front glass and the
graded liquid on curved paths too (so the camera sees the beam displaced, as a real camera does),
gather the beam radiance estimate

    L(camera) = sum_j K(d_j) DeltaPhi_j P(omega_j . omega_view) tau_j / n(u_j)^2,

with K the 2D Epanechnikov kernel of radius r in the distance d_j from photon j to the camera
ray, DeltaPhi_j the power the photon scatters, P the Henyey-Greenstein phase function, tau_j the
camera ray's transmittance (Fresnel factors and exp(-sigma_t s)) from u_j to the camera, and the
1/n^2 that turns radiance in the liquid into basic radiance L/n^2, which is what crosses the
interfaces to the camera in air unchanged apart from the Fresnel factors.

The image holds radiance in W m^-2 sr^-1: channels R, G, B (the laser's colour times its
radiance, plus the ambient-lit background), and ground-truth channels ``truth.dist_px``
(distance to the true beam centerline as the camera sees it) and ``truth.depth_m`` (camera-space
depth of that centerline point). The header holds the full config and the ground truth (true 3D
beam path; its projection in pixels) as JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numba as nb
import numpy as np
from numba import njit

from .. import __version__, config
from ..atomic import check_writable
from ..errors import InputError
from ..optics import camera as cammod
from ..optics import scene as sc
from ..optics import tracer as tr
from ..optics.stratified import polyline as spl
from ..physics import medium as md
from . import photons as ph
from . import pixels as px
from . import truth

_INV_4PI = 1.0 / (4.0 * math.pi)
_CAMERA_POINTS = 4096  # polyline capacity of a camera ray (its settings' max_points)
_TILE = 8  # px: the camera stage's unit of parallel work


@njit(cache=True, inline="always", error_model="numpy")
def _hg(cos_t, g):
    """Henyey-Greenstein phase function, 1/sr."""
    den = 1.0 + g * g - 2.0 * g * cos_t
    return _INV_4PI * (1.0 - g * g) / (den * math.sqrt(den))


@njit(cache=True, inline="always", error_model="numpy")
def _herm(P, D, s, j, u, out):
    """Cubic Hermite point on polyline interval j at fraction u (tangents = directions * length)."""
    ds = s[j + 1] - s[j]
    u2 = u * u
    u3 = u2 * u
    h00 = 2 * u3 - 3 * u2 + 1
    h10 = u3 - 2 * u2 + u
    h01 = -2 * u3 + 3 * u2
    h11 = u3 - u2
    for a in range(3):
        out[a] = h00 * P[j, a] + h10 * ds * D[j, a] + h01 * P[j + 1, a] + h11 * ds * D[j + 1, a]


@njit(cache=True, error_model="numpy")
def _gather_segment(A, B, s_a, s_b, trans_a, sig_t, grid_o, cell, gshape, gstart, gpos, gdir, gpow,
                    radius, g, lkind, lpar, ltab):
    """Beam radiance gathered from photons within ``radius`` of the short chord A-B."""
    ex, ey, ez = B[0] - A[0], B[1] - A[1], B[2] - A[2]
    L2 = ex * ex + ey * ey + ez * ez
    if L2 <= 0.0:
        return 0.0
    inv_len = 1.0 / math.sqrt(L2)
    vx, vy, vz = -ex * inv_len, -ey * inv_len, -ez * inv_len  # toward the camera
    ci = int(math.floor((A[0] - grid_o[0]) / cell))
    cj = int(math.floor((A[1] - grid_o[1]) / cell))
    ck = int(math.floor((A[2] - grid_o[2]) / cell))
    nx, ny, nz = gshape[0], gshape[1], gshape[2]
    if ci < -1 or cj < -1 or ck < -1 or ci > nx or cj > ny or ck > nz:
        return 0.0
    r2 = radius * radius
    knorm = 2.0 / (math.pi * r2)
    total = 0.0
    for i in range(max(ci - 1, 0), min(ci + 2, nx)):
        for j in range(max(cj - 1, 0), min(cj + 2, ny)):
            base = (i * ny + j) * nz
            for k in range(max(ck - 1, 0), min(ck + 2, nz)):
                c = base + k
                for p in range(gstart[c], gstart[c + 1]):
                    px, py, pz = gpos[p, 0] - A[0], gpos[p, 1] - A[1], gpos[p, 2] - A[2]
                    t = (px * ex + py * ey + pz * ez) / L2
                    if t < 0.0 or t >= 1.0:  # each photon counts on the one chord it projects into
                        continue
                    dx, dy, dz = px - t * ex, py - t * ey, pz - t * ez
                    d2 = dx * dx + dy * dy + dz * dz
                    if d2 >= r2:
                        continue
                    cos_t = gdir[p, 0] * vx + gdir[p, 1] * vy + gdir[p, 2] * vz
                    n2, _, _, _ = md.n2_half_grad(lkind, lpar, ltab, gpos[p, 0], gpos[p, 1], gpos[p, 2])
                    tau = sig_t * (s_a + t * (s_b - s_a))
                    total += knorm * (1.0 - d2 / r2) * gpow[p] * _hg(cos_t, g) * trans_a * math.exp(-tau) / n2
    return total


# res[] of one camera ray: beam and background radiance, then where the ray crosses the
# background plane (x, y, z, arc length) and the beam plane y = beam_y in the liquid (x, y, z, s)
R_BEAM, R_BG, R_BGX, R_BGS, R_BPX, R_BPS, N_RES = 0, 1, 2, 5, 6, 9, 10


@njit(cache=True, error_model="numpy")
def _shade(origin, direction, boxes, box_med, kinds, pars, tab, off, sigt, opts, exact, liquid_box, tank_box,
           n2cam, grid_o, cell, gshape, gstart, gpos, gdir, gpow, radius, g, bg, mk, mtex, beam_y,
           P, D, s, o, w, ta, tp, ev, rng, A, B, M, res):
    """Trace one camera ray and fill ``res`` (``R_*``); return its integration steps (quadrature
    panels with ``exact``: the stratified solver's polyline, :mod:`pipeline.optics.stratified.polyline`)."""
    lm = box_med[0]
    lkind, lpar, ltab = kinds[lm], pars[lm], tab[off[lm]:off[lm + 1]]
    sig_l = sigt[lm]
    if exact:
        # the polyline gets points every step only in the photon grid's slab (the chords the
        # gather reads; the test below skips the others) and one on the beam plane
        band_lo, band_hi = 1.0, 0.0
        if gpos.shape[0] > 0:
            band_lo, band_hi = grid_o[1] - 2 * radius, grid_o[1] + cell * gshape[1] + 2 * radius
        npts, steps = spl.camera_polyline(boxes, box_med, kinds, pars, tab, off, sigt, origin, direction,
                                          opts[tr.O_SMAX], int(opts[tr.O_MAXEV]), opts[tr.O_FRACS], opts[tr.O_H],
                                          band_lo, band_hi, beam_y, P, D, s, o, w, ta, tp)
    else:
        st, npts, nev, reg, steps = tr.trace_one(origin, direction, -1, 1.0, 0.0, 0.0, 0.0, boxes, box_med,
                                                 kinds, pars, tab, off, sigt, opts, rng, P, D, s, o, w, ta, tp, ev)
    for q in range(2, N_RES):
        res[q] = np.nan
    beam = 0.0
    for j in range(npts - 1):
        ds = s[j + 1] - s[j]
        if ds <= 0.0:
            continue
        _herm(P, D, s, j, 0.5, M)
        if not (liquid_box[0] <= M[0] <= liquid_box[1] and liquid_box[2] <= M[1] <= liquid_box[3]
                and liquid_box[4] <= M[2] <= liquid_box[5]):
            continue
        if math.isnan(res[R_BPS]) and (P[j, 1] - beam_y) * (P[j + 1, 1] - beam_y) <= 0.0:
            u = truth.hermite_plane_u(P, D, s, j, 0.0, 1.0, 0.0, beam_y)
            _herm(P, D, s, j, u, A)
            res[R_BPX], res[R_BPX + 1], res[R_BPX + 2] = A[0], beam_y, A[2]
            res[R_BPS] = s[j] + u * ds
        if gpos.shape[0] == 0:
            continue
        # skip chords whose bounding box (plus the kernel) misses the photon grid
        lo_y = min(P[j, 1], P[j + 1, 1]) - 2 * radius
        hi_y = max(P[j, 1], P[j + 1, 1]) + 2 * radius
        if hi_y < grid_o[1] or lo_y > grid_o[1] + cell * gshape[1]:
            continue
        m = int(math.ceil(ds / radius))
        trans = w[j + 1] * math.exp(-ta[j])
        _herm(P, D, s, j, 0.0, A)
        for q in range(m):
            _herm(P, D, s, j, (q + 1.0) / m, B)
            beam += _gather_segment(A, B, (q * ds) / m, ((q + 1.0) * ds) / m, trans, sig_l, grid_o,
                                    cell, gshape, gstart, gpos, gdir, gpow, radius, g, lkind, lpar, ltab)
            A[0], A[1], A[2] = B[0], B[1], B[2]
    res[R_BEAM] = beam
    # the background plane y = bg[1], seen where the ray crosses it outside the tank
    res[R_BG] = 0.0
    if bg[0] > 0.0:
        for j in range(npts - 1):
            y0, y1 = P[j, 1] - bg[1], P[j + 1, 1] - bg[1]
            if y0 == y1 or (y0 > 0.0) == (y1 > 0.0) or _in_box(tank_box, P[j]):
                continue
            t = y0 / (y0 - y1)
            x = P[j, 0] + t * (P[j + 1, 0] - P[j, 0])
            z = P[j, 2] + t * (P[j + 1, 2] - P[j, 2])
            res[R_BGX], res[R_BGX + 1], res[R_BGX + 2] = x, bg[1], z
            res[R_BGS] = s[j] + t * (s[j + 1] - s[j])
            fa, fb = (x - bg[2]) / bg[4], (z - bg[3]) / bg[4]
            inside = 0.0 <= fa < bg[7] and 0.0 <= fb < bg[8]
            if not inside:
                lum = bg[9]
            elif bg[10] > 0.0:
                # band-limited edges (a print seen through real optics): a smooth square
                # wave per axis, so point samples locate edges and corners without bias
                sa = math.tanh(math.sin(math.pi * fa) / bg[10])
                sb = math.tanh(math.sin(math.pi * fb) / bg[10])
                lum = bg[6] + (bg[5] - bg[6]) * 0.5 * (1.0 + sa * sb)
            else:
                a, b = int(math.floor(fa)), int(math.floor(fb))
                lum = bg[5] if (a + b) % 2 == 0 else bg[6]
            res[R_BG] = lum * w[j + 1] * math.exp(-ta[j + 1])
            break
    # basic radiance L/n^2 arrives at the camera; a camera under water sees n^2 times it
    res[R_BEAM] *= n2cam
    res[R_BG] *= n2cam
    # ArUco markers printed on white paper, stuck on the outer face of the front glass:
    # opaque, so a ray that first meets the glass inside one sees only the print
    if npts > 1:
        for q in range(mk.shape[0]):
            if abs(P[1, 1] - mk[q, 0]) > 1e-9:
                continue
            uu = (P[1, 0] - mk[q, 1]) / mk[q, 3]
            vv = (mk[q, 2] - P[1, 2]) / mk[q, 4]
            mg = mk[q, 7]
            if -mg <= uu < 1.0 + mg and -mg <= vv < 1.0 + mg:
                lum = bg[5] if bg[5] > 0.0 else 0.05
                if 0.0 <= uu < 1.0 and 0.0 <= vv < 1.0:
                    S = int(mk[q, 6])
                    if mtex[int(mk[q, 5]) + int(vv * S) * S + int(uu * S)] < 128:
                        lum = bg[6] if bg[6] > 0.0 else 0.003
                res[R_BEAM] = 0.0
                res[R_BG] = lum
                break
    return steps


def beam_photon_grid(cfg: dict, scene: sc.Scene) -> ph.PhotonGrid:
    """The laser's first-scattering photon map (``render.sub_rays``, ``photon_spacing``, ``seed``),
    binned for gathers of ``render.kernel_radius``."""
    r = cfg["render"]
    photons, _ = ph.first_scatter_photons(cfg, scene, tr.settings_from_config(cfg), r["sub_rays"],
                                          ph.photon_spacing(r), seed=r["seed"])
    return ph.PhotonGrid.build(photons, r["kernel_radius"])


def gather_arguments(cfg: dict, scene: sc.Scene, cam: cammod.Camera, pixels: np.ndarray,
                     grid: ph.PhotonGrid) -> tuple:
    """The arguments of :func:`_render_kernel` for one camera ray through each of ``pixels`` (N, 2);
    its output, (N, 2) beam and background radiance, is the second last (``args[-2]``)."""
    liquid = scene.media[scene.box_medium[sc.LIQUID]]
    boxes, box_med, kinds, pars, tab, off, sigt = scene.packed()
    o, d = cam.pixel_rays(np.asarray(pixels, float))
    return (np.ascontiguousarray(o), np.ascontiguousarray(d), boxes, box_med, kinds, pars, tab, off, sigt,
            _camera_settings().options(True), exact_camera_rays(cfg, kinds), boxes[sc.LIQUID].copy(),
            boxes[sc.GLASS].copy(), 1.0, grid.origin, grid.cell, grid.shape, grid.start, grid.position,
            grid.direction, grid.power,
            cfg["render"]["kernel_radius"], liquid.hg_g, _background_params(cfg), *_marker_params(cfg),
            np.zeros((len(o), 2)), np.zeros(len(o), np.int64))


def radiance_at_pixels(cfg: dict, scene: sc.Scene, cam: cammod.Camera, pixels: np.ndarray) -> np.ndarray:
    """Noise-free single-scattering radiance (N, 2: beam, background) of one camera ray through each
    of ``pixels``: the image :func:`render` would give at those pixel centres, without the rest."""
    args = gather_arguments(cfg, scene, cam, pixels, beam_photon_grid(cfg, scene))
    _render_kernel(*args)
    return args[-2]


@njit(cache=True, parallel=True, error_model="numpy")
def _render_kernel(origins, dirs, boxes, box_med, kinds, pars, tab, off, sigt, opts, exact, liquid_box,
                   tank_box, n2cam, grid_o, cell, gshape, gstart, gpos, gdir, gpow, radius, g, bg, mk, mtex,
                   out, out_steps):
    """Given camera rays (beam and background radiance into ``out``), for the gather bench."""
    n = origins.shape[0]
    chunk = 256
    nchunks = (n + chunk - 1) // chunk
    cap = int(opts[tr.O_MAXEV])
    maxp = _CAMERA_POINTS
    for c in nb.prange(nchunks):
        P, D = np.empty((maxp, 3)), np.empty((maxp, 3))
        s, o, w, ta, tp = np.empty(maxp), np.empty(maxp), np.empty(maxp), np.empty(maxp), np.empty(maxp)
        ev = np.empty((max(cap, 1), tr.EV_FIELDS))
        rng = np.zeros(1, np.uint64)
        A, B, M, res = np.empty(3), np.empty(3), np.empty(3), np.empty(N_RES)
        for i in range(c * chunk, min(n, (c + 1) * chunk)):
            out_steps[i] = _shade(origins[i], dirs[i], boxes, box_med, kinds, pars, tab, off, sigt, opts, exact,
                                  liquid_box, tank_box, n2cam, grid_o, cell, gshape, gstart, gpos, gdir, gpow,
                                  radius, g, bg, mk, mtex, np.nan, P, D, s, o, w, ta, tp, ev, rng, A, B, M, res)
            out[i, 0] = res[R_BEAM]
            out[i, 1] = res[R_BG]


@njit(cache=True, parallel=True, error_model="numpy")
def _camera_kernel(row0, row1, W, tile, order, kmap, filt, fsig, seed, center, lens, lk, tilt, Rm,
                   boxes, box_med, kinds, pars, tab, off, sigt, opts, exact, liquid_box, tank_box, n2cam,
                   grid_o, cell, gshape, gstart, gpos, gdir, gpow, radius, g, bg, mk, mtex, beam_y,
                   want_map, out, out_map, out_steps):
    """Rows [row0, row1) of the image, tile by tile on every core.

    ``order`` permutes the tiles so that each thread's contiguous share of the prange mixes
    cheap (air) and costly (graded liquid) tiles. A pixel's samples depend only on its index and
    ``seed`` (:func:`pipeline.render.pixels.pixel_shift`), so the result does not depend on the
    threads or the tiling. ``kmap`` (rows, W): each pixel's k. ``out`` (rows, W, 2): beam and
    background radiance averaged over its k x k samples; ``out_map`` (rows, W, 8) the centre
    ray's background / beam-plane hits. A pixel whose k is 0 is left as it is.
    """
    ntx = (W + tile - 1) // tile
    cap = int(opts[tr.O_MAXEV])
    maxp = _CAMERA_POINTS
    for it in nb.prange(order.shape[0]):
        t = order[it]
        ty, tx = t // ntx, t % ntx
        P, D = np.empty((maxp, 3)), np.empty((maxp, 3))
        s, o, w, ta, tp = np.empty(maxp), np.empty(maxp), np.empty(maxp), np.empty(maxp), np.empty(maxp)
        ev = np.empty((max(cap, 1), tr.EV_FIELDS))
        rng = np.zeros(1, np.uint64)
        A, B, M, res = np.empty(3), np.empty(3), np.empty(3), np.empty(N_RES)
        d = np.empty(3)
        nsteps = 0
        for r in range(row0 + ty * tile, min(row1, row0 + (ty + 1) * tile)):
            for c in range(tx * tile, min(W, (tx + 1) * tile)):
                k = int(kmap[r - row0, c])
                if k == 0:  # already rendered (a pilot's centre ray where one ray is the estimate)
                    continue
                acc0, acc1 = 0.0, 0.0
                for j in range(k * k):
                    du, dv = px.sample_offset(j, k, seed, r * W + c, filt, fsig)
                    px.pixel_direction(c + du, r + dv, lens, lk, tilt, Rm, d)
                    nsteps += _shade(center, d, boxes, box_med, kinds, pars, tab, off, sigt, opts, exact, liquid_box,
                                     tank_box, n2cam, grid_o, cell, gshape, gstart, gpos, gdir, gpow, radius, g,
                                     bg, mk, mtex, beam_y, P, D, s, o, w, ta, tp, ev, rng, A, B, M, res)
                    acc0 += res[R_BEAM]
                    acc1 += res[R_BG]
                out[r - row0, c, 0] = acc0 / (k * k)
                out[r - row0, c, 1] = acc1 / (k * k)
                if want_map:
                    if k > 1:  # the map is the pixel centre's ray
                        px.pixel_direction(float(c), float(r), lens, lk, tilt, Rm, d)
                        nsteps += _shade(center, d, boxes, box_med, kinds, pars, tab, off, sigt, opts, exact,
                                         liquid_box, tank_box, n2cam, grid_o, cell, gshape, gstart, gpos, gdir, gpow,
                                         radius, g, bg, mk, mtex, beam_y, P, D, s, o, w, ta, tp, ev, rng, A, B, M, res)
                    for q in range(8):
                        out_map[r - row0, c, q] = res[R_BGX + q]
        out_steps[it] = nsteps


@njit(cache=True, inline="always", error_model="numpy")
def _in_box(b, p):
    return b[0] < p[0] < b[1] and b[2] < p[1] < b[3] and b[4] < p[2] < b[5]


# --------------------------------------------------------------------------- scene set-up


def laser_rgb(wavelength: float) -> np.ndarray:
    """Linear sRGB colour of a monochromatic source, normalised to unit luminance-weighted sum.

    A coarse piecewise-linear visible-spectrum ramp (after Bruton's wavelength-to-RGB), enough
    to tell a green laser (532 nm) from a red one (633/650 nm).
    """
    nm = wavelength * 1e9
    if nm < 440:
        rgb = [(440 - nm) / 60, 0.0, 1.0]
    elif nm < 490:
        rgb = [0.0, (nm - 440) / 50, 1.0]
    elif nm < 510:
        rgb = [0.0, 1.0, (510 - nm) / 20]
    elif nm < 580:
        rgb = [(nm - 510) / 70, 1.0, 0.0]
    elif nm < 645:
        rgb = [1.0, (645 - nm) / 65, 0.0]
    else:
        rgb = [1.0, 0.0, 0.0]
    rgb = np.asarray(rgb)
    return rgb / (0.2126 * rgb[0] + 0.7152 * rgb[1] + 0.0722 * rgb[2])


def _camera_settings() -> tr.TraceSettings:
    # RK4 at 2 mm: within ~3e-7 m of the exact ray (render.camera_rays: exact) at the board of
    # configs/checkerboard.yaml (tests/test_camera_rays.py allows 2e-6), far below a pixel there
    return tr.TraceSettings(method="rk4", step=2e-3, max_length=5.0, max_events=32, max_points=_CAMERA_POINTS,
                            policy="dominant")


def exact_camera_rays(cfg: dict, kinds: np.ndarray) -> bool:
    """Whether the camera rays are traced by the exact stratified solver (``render.camera_rays``:
    exact, and every medium of the scene, packed ``kinds``, depends on z only) rather than RK4."""
    return cfg["render"].get("camera_rays", "rk4") == "exact" and spl.is_z_only(kinds)


def _check_scene(cfg: dict, cam: cammod.Camera, scene: sc.Scene) -> None:
    t = cfg["tank"]
    corners = np.array([[x, y, z] for x in (0, t["inner_length"]) for y in (0, t["inner_width"])
                        for z in (0, t["liquid_height"])])
    pc = (corners - cam.center) @ cam.R.T
    if np.all(pc[:, 2] <= 0):
        raise InputError("camera: the tank is behind the camera (check camera.position and camera.target).")
    uv = cam.project(corners[pc[:, 2] > 0])
    if (uv[:, 0].max() < 0 or uv[:, 0].min() > cam.width or uv[:, 1].max() < 0 or uv[:, 1].min() > cam.height):
        raise InputError("camera: the camera sees no part of the tank's liquid (check camera.position, "
                         "camera.target and the focal length).")
    if cfg["render"]["laser"] and sc.LIQUID not in _regions_hit(cfg, scene):
        raise InputError("laser: the laser beam never reaches the liquid (it misses the tank or is "
                         "reflected away at the wall).")


def _regions_hit(cfg: dict, scene: sc.Scene) -> set:
    p = tr.trace(scene, cfg["laser"]["position"], cfg["laser"]["direction"],
                 tr.TraceSettings(max_length=5.0, max_points=200000))
    return {int(e[tr.EV_TO]) for e in p.events}


def render_settings(cfg: dict) -> dict:
    """The ``render`` section with defaults."""
    return cfg["render"]


def estimate_memory(cfg: dict) -> float:
    """Bytes the render will need (photons + image buffers), to refuse absurd configs."""
    r = cfg["render"]
    cam = cfg["camera"]
    length = cfg["tracer"]["max_length"]
    n_first = r["sub_rays"] * length / ph.photon_spacing(r) * 4  # a few bright branches per sub-ray
    n_walk = r["photons"] * (min(r["max_orders"], 12) * 7 * 8) if r["mode"] == "multiple" else 0
    pixels = cam["width"] * cam["height"]
    return n_first * 7 * 8 * 2 + n_walk + pixels * 8 * 12


#: Relative contrast between a pixel centre and a neighbour's that marks an edge pixel
#: (``render.edge_supersample``): a hard edge's is ~1, a smooth gradient's per pixel far below.
EDGE_CONTRAST = 0.05


def edge_pixels(centre: np.ndarray, pixel_filter: str, sigma: float = px.GAUSSIAN_SIGMA) -> np.ndarray:
    """Pixels whose filter footprint an edge may cross: where the radiance at the pixel centres
    within the filter's reach (:func:`pipeline.render.pixels.filter_reach`: one pixel for the
    box, two for the tent and the Gaussian of sigma 0.5 px, three for sigma 0.7) differs by more
    than :data:`EDGE_CONTRAST` of the largest."""
    from scipy.ndimage import maximum_filter, minimum_filter

    size = 2 * px.filter_reach(pixel_filter, sigma) + 1
    hi, lo = maximum_filter(centre, size=size, mode="nearest"), minimum_filter(centre, size=size, mode="nearest")
    return hi - lo > EDGE_CONTRAST * hi


def pixel_sampling(render: dict) -> tuple[str, int, int, float]:
    """How :func:`camera_stage` samples a pixel, from the config's ``render`` section: the pixel
    filter, ``supersample`` k, ``edge_supersample`` ke (k when unset: no pilot pass) and the
    Gaussian's sigma (``pixel_filter_sigma``, an optional key: absent, Mitsuba's 0.5 px). The
    image-offset model of the fit (:func:`pipeline.infer.photo_offset.render_band`) samples its
    band of pixels by the same rules."""
    k = int(render.get("supersample") or 1)
    return (str(render.get("pixel_filter", "box")), k, int(render.get("edge_supersample") or k),
            float(render.get("pixel_filter_sigma") or px.GAUSSIAN_SIGMA))


def camera_stage(cfg: dict, cam: cammod.Camera, scene: sc.Scene, grid: ph.PhotonGrid, hg_g: float,
                 progress: bool = True, want_map: bool = False) -> dict:
    """Trace the camera rays of every pixel (``render.supersample``^2 per pixel, filtered as
    ``render.pixel_filter``; :mod:`pipeline.render.pixels`) on every core, tile by tile.

    With ``render.edge_supersample`` = ke > supersample, a pilot pass traces each pixel centre
    first, and the pixels near an edge (:func:`edge_pixels`) get ke^2 samples: a stratified
    estimate's error lives on edges (a uniform region's samples all agree), so that is where
    samples pay. The choice depends on the scene only, never on the random samples it then
    takes, so each pixel's estimate stays unbiased; the pilot's centre rays are the ray map.

    Returns
    -------
    dict
        ``out`` (H, W, 2): beam and background radiance; ``map`` (H, W, 8) or None: where each
        pixel centre's ray crosses the background plane (x, y, z, arc length) and the beam plane
        y = laser y inside the liquid (x, y, z, arc length), NaN where it does not;
        ``stats``: timings (wall and process CPU) and counts.
    """
    from tqdm import tqdm

    r = cfg["render"]
    W, H = cam.width, cam.height
    opts = _camera_settings().options(True)
    boxes, box_med, kinds, pars, tab, off, sigt = scene.packed()
    bg = _background_params(cfg)
    mk, mtex = _marker_params(cfg)
    reg = scene.region_of(cam.center)
    n2cam = float(scene.media[scene.box_medium[reg]].index(cam.center[None])[0] ** 2)
    lens, lk, tilt, Rm = px.lens_params(cam)
    exact = exact_camera_rays(cfg, kinds)
    filt, k, ke, fsig = pixel_sampling(r)
    out = np.zeros((H, W, 2))
    rmap = np.full((H, W, 8), np.nan) if want_map else np.zeros((1, 1, 8))
    band = 8 * _TILE
    ntx = (W + _TILE - 1) // _TILE
    steps = 0
    t0, c0 = time.perf_counter(), time.process_time()
    passes = 2 if ke > k else 1
    bar = tqdm(total=H * passes, desc="camera rows", disable=not progress, leave=False)

    def run(kmap: np.ndarray, image: np.ndarray, with_map: bool) -> int:
        n = 0
        for r0 in range(0, H, band):
            r1 = min(H, r0 + band)
            nt = ntx * ((r1 - r0 + _TILE - 1) // _TILE)
            order = np.random.default_rng(nt).permutation(nt)  # fixed: it only balances the threads
            st = np.zeros(nt, np.int64)
            _camera_kernel(r0, r1, W, _TILE, order, kmap[r0:r1], px.FILTERS[filt], fsig, r["seed"],
                           cam.center, lens, lk, tilt, Rm, boxes, box_med, kinds, pars, tab, off, sigt, opts, exact,
                           boxes[sc.LIQUID].copy(), boxes[sc.GLASS].copy(), n2cam, grid.origin, grid.cell, grid.shape,
                           grid.start, grid.position, grid.direction, grid.power, r["kernel_radius"], hg_g, bg, mk,
                           mtex, float(cfg["laser"]["position"][1]), with_map, image[r0:r1],
                           rmap[r0:r1] if with_map else rmap, st)
            n += int(st.sum())
            bar.update(r1 - r0)
        return n

    kmap = np.full((H, W), k, np.uint8)
    if passes == 2:  # a pilot of pixel centres finds the edges, which then get ke x ke samples
        pilot = np.zeros((H, W, 2))
        steps += run(np.ones((H, W), np.uint8), pilot, want_map)
        edges = edge_pixels(pilot.sum(axis=2), filt, fsig)
        kmap[edges] = ke
        if k == 1:  # one ray away from the edges: the pilot's
            out[:] = pilot
            kmap[~edges] = 0
    steps += run(kmap, out, want_map and passes == 1)
    bar.close()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    rays = int(np.sum(kmap.astype(np.int64) ** 2)) + (H * W if passes == 2 else 0)  # the image's, pilot included
    map_rays = H * W if want_map and passes == 1 and k > 1 else 0
    stats = dict(seconds_camera=wall, cpu_seconds_camera=cpu, camera_cpu_over_wall=cpu / wall if wall > 0 else 0.0,
                 camera_threads=nb.get_num_threads(), camera_rays=rays + map_rays, rays_per_px=rays / (H * W),
                 edge_pixel_fraction=float(np.mean(kmap == ke)) if passes == 2 else 0.0,
                 camera_ray_steps=steps, camera_ray_steps_per_s=steps / wall if wall > 0 else 0.0,
                 camera_tracer="exact" if exact else "rk4")
    return dict(out=out, map=rmap if want_map else None, stats=stats)


def render(cfg: dict, progress: bool = True, want_map: bool = False) -> dict:
    """Render the scene of a validated config.

    ``want_map``: also return ``raymap`` (see :func:`camera_stage`).

    Returns
    -------
    dict
        ``rgb`` (H, W, 3) float32 radiance, ``beam`` (H, W) beam radiance, ``background`` (H, W),
        ``truth_dist_px``, ``truth_depth_m`` (H, W), ``truth`` (JSON-able ground truth),
        ``stats`` (timings and counts), ``raymap`` (H, W, 8) or None.
    """
    from tqdm import tqdm

    r = cfg["render"]
    cam = cammod.camera_from_config(cfg["camera"])
    liquid = md.liquid_from_config(cfg)
    scene = sc.tank_scene(cfg, liquid=liquid, extra_points=np.array([cam.center]))
    _check_scene(cfg, cam, scene)
    need = estimate_memory(cfg)
    if need > r["max_memory_gb"] * 2**30:
        raise InputError(f"render: this config would need about {need / 2**30:.1f} GiB "
                         f"(render.max_memory_gb = {r['max_memory_gb']}); lower render.photons, "
                         f"render.sub_rays or the camera resolution.")
    stats: dict = {}
    settings = tr.settings_from_config(cfg)
    photons, branches = ph.Photons.concat([]), []
    t0 = time.perf_counter()
    if r["laser"]:
        bar = tqdm(total=r["sub_rays"], desc="laser sub-rays", disable=not progress, leave=False)
        photons, branches = ph.first_scatter_photons(cfg, scene, settings, r["sub_rays"], ph.photon_spacing(r),
                                                     seed=r["seed"], progress=bar)
        bar.close()
    stats["seconds_photons_first"] = time.perf_counter() - t0
    stats["photons_first"] = len(photons)
    if r["laser"] and r["mode"] == "multiple":
        t0 = time.perf_counter()
        wseed = r["seed"] + 1 if r["walk_seed"] is None else r["walk_seed"]
        walk, balance = ph.random_walk_photons(cfg, scene, r["photons"], seed=wseed,
                                               max_orders=r["max_orders"])
        stats["seconds_photons_walk"] = time.perf_counter() - t0
        stats["photons_walk"] = len(walk)
        stats["walk_balance"] = balance
        stats["photons_per_s"] = r["photons"] / stats["seconds_photons_walk"]
        photons = ph.Photons.concat([photons, walk])
    grid = ph.PhotonGrid.build(photons, r["kernel_radius"])

    cam_out = camera_stage(cfg, cam, scene, grid, liquid.hg_g, progress=progress, want_map=want_map)
    stats.update(cam_out["stats"])
    out = cam_out["out"].reshape(-1, 2)
    W, H = cam.width, cam.height
    beam = out[:, 0].reshape(H, W)
    background = out[:, 1].reshape(H, W)
    rgb = beam[..., None] * laser_rgb(cfg["laser"]["wavelength"]) + background[..., None]

    t0 = time.perf_counter()
    if r["laser"]:
        gt = truth.ground_truth(cfg, scene, cam)
        dist, depth = truth.distance_channels(gt, cam)
    else:
        gt = dict(beam_xyz_m=[], beam_px=[], visible=[], depth_m=[], events=[])
        dist, depth = np.full((H, W), np.inf), np.full((H, W), np.nan)
    stats["seconds_truth"] = time.perf_counter() - t0
    return dict(rgb=rgb.astype(np.float32), beam=beam, background=background, truth_dist_px=dist,
                truth_depth_m=depth, truth=gt, stats=stats, camera=cam, scene=scene, raymap=cam_out["map"])


def _marker_params(cfg: dict) -> tuple[np.ndarray, np.ndarray]:
    """Marker placements (plane y, top-left x and z, width, height, texture offset, texture
    size, white margin) and their bit images from cv2.aruco, for the kernel."""
    import cv2

    from ..measure.markers import markers_from_config

    sec = cfg.get("markers") or {}
    if not sec.get("items"):
        return np.zeros((0, 8)), np.zeros(1, np.uint8)
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, sec["dictionary"]))
    rows, texs, off = [], [], 0
    for m in markers_from_config(sec):
        c = m["corners_world"]
        tex = cv2.aruco.generateImageMarker(dictionary, m["id"], 120)
        S = tex.shape[0]
        rows.append([c[0, 1], c[0, 0], c[0, 2], c[1, 0] - c[0, 0], c[0, 2] - c[3, 2], off, S, 0.25])
        texs.append(tex.ravel())
        off += tex.size
    return np.array(rows, float), np.concatenate(texs).astype(np.uint8)


def _background_params(cfg: dict) -> np.ndarray:
    bg = cfg["render"]["background"]
    p = np.zeros(11)
    if bg["type"] == "checkerboard":
        p[:11] = [1.0, bg["plane_y"], bg["origin"][0], bg["origin"][1], bg["square"], bg["white"], bg["black"],
                  bg["squares"][0], bg["squares"][1], bg["wall"], bg["edge_softness"]]
    elif bg["type"] == "wall":
        p[:10] = [1.0, bg["plane_y"], 0, 0, 1.0, 0, 0, 0, 0, bg["wall"]]
    return p


# --------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("config", help="scene config (YAML)")
    parser.add_argument("-o", "--output", required=True, help="OpenEXR image to write")
    parser.add_argument("--preview", help="also write an 8-bit sRGB PNG preview here")
    parser.add_argument("--photo", help="also write a photo-like JPEG (noise, Bayer, JPEG) here")
    parser.add_argument("--raymap", help="also write each pixel centre's ray map here (.npz: where the "
                        "camera ray meets the background plane and the beam plane, and its path length)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def command(args: argparse.Namespace) -> int:
    cfg = config.load(args.config)
    if args.raymap and not args.raymap.endswith(".npz"):
        raise InputError(f"--raymap {args.raymap}: the ray map is a NumPy .npz file; give a name ending in .npz.")
    for p in (args.output, args.preview, args.photo, args.raymap):
        if p:
            check_writable(p)
    res = render(cfg, progress=not args.quiet, want_map=bool(args.raymap))
    from .. import imageio
    from . import photo
    from ..physics import index_table

    header = dict(config=json.dumps(cfg), truth=json.dumps(res["truth"]), software=f"rrte {__version__}",
                  units="W m^-2 sr^-1 (linear radiance)")
    record = index_table.record_for(cfg["medium"], cfg["tank"]["liquid_height"])
    if record is not None:  # the closed-form media use no table
        header["index_table"] = json.dumps(record)
    chans = {"R": res["rgb"][..., 0], "G": res["rgb"][..., 1], "B": res["rgb"][..., 2],
             "truth.dist_px": res["truth_dist_px"].astype(np.float32),
             "truth.depth_m": res["truth_depth_m"].astype(np.float32)}
    imageio.write_exr(args.output, chans, header)
    if args.preview:
        from . import preview
        preview.write_preview(args.preview, res["rgb"], cfg, res["scene"], res["camera"])
    if args.photo:
        photo.write_photo(args.photo, res["rgb"], cfg)
    if args.raymap:
        write_raymap(args.raymap, res["raymap"], cfg)
    s = res["stats"]
    print(f"{args.output}: {res['camera'].width}x{res['camera'].height}, {s['photons_first']} first-scatter "
          f"photons, camera {s['seconds_camera']:.1f} s")
    return 0


def write_raymap(path: str, rmap: np.ndarray, cfg: dict) -> None:
    """Write a ray map (:func:`camera_stage`) as .npz, atomically.

    Arrays (H x W per pixel, world metres, NaN where the pixel centre's ray does not get there):
    ``background_xyz_m`` (H, W, 3) where it meets the background plane y = ``background_plane_y_m``
    outside the tank, ``background_path_m`` its arc length from the camera centre there;
    ``beam_plane_xyz_m``, ``beam_plane_path_m`` the same for the first crossing of the beam plane
    y = ``beam_plane_y_m`` (the laser's y) inside the liquid. A BOS user reads the displacement
    field as ``background_xyz_m`` here minus the same map of a homogeneous tank.
    """
    from ..atomic import atomic_path

    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(
                f, background_xyz_m=rmap[..., 0:3].astype(np.float64), background_path_m=rmap[..., 3],
                beam_plane_xyz_m=rmap[..., 4:7], beam_plane_path_m=rmap[..., 7],
                background_plane_y_m=np.float64(cfg["render"]["background"]["plane_y"]),
                beam_plane_y_m=np.float64(cfg["laser"]["position"][1]),
                pixel="centre of pixel (col, row) is at (col, row), OpenCV convention",
                config=json.dumps(cfg))


def _kdtree_gather(scene: sc.Scene, cam: cammod.Camera, grid: ph.PhotonGrid, pixels: np.ndarray,
                   radius: float, g: float) -> np.ndarray:
    """The baseline a user would write: scipy's cKDTree over the photons, queried along each
    camera ray's chords (same rays, same kernel, same estimate; no Numba)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(grid.position)
    liquid = scene.media[scene.box_medium[sc.LIQUID]]
    sig = liquid.sigma_s + liquid.sigma_a
    o, d = cam.pixel_rays(pixels)
    out = np.zeros(len(pixels))
    st = _camera_settings()
    for i in range(len(pixels)):
        p = tr.trace(scene, o[i], d[i], st)
        for j in range(len(p.points) - 1):
            ds = p.s[j + 1] - p.s[j]
            mid = ph.hermite(p.points[j], p.points[j + 1], p.directions[j] * ds, p.directions[j + 1] * ds, 0.5)
            if ds <= 0 or not ph.in_liquid(scene, mid[None])[0]:
                continue
            m = int(np.ceil(ds / radius))
            u = np.linspace(0, 1, m + 1)
            pts = ph.hermite(p.points[j], p.points[j + 1], p.directions[j] * ds, p.directions[j + 1] * ds, u)
            trans = p.weight[j + 1] * np.exp(-p.optical_depth[j])
            for q in range(m):
                A, B = pts[q], pts[q + 1]
                e = B - A
                L2 = e @ e
                cand = tree.query_ball_point(0.5 * (A + B), radius + 0.5 * np.sqrt(L2))
                if not cand:
                    continue
                P = grid.position[cand] - A
                t = P @ e / L2
                dd = P - t[:, None] * e
                d2 = (dd**2).sum(1)
                ok = (t >= 0) & (t < 1) & (d2 < radius**2)
                if not ok.any():
                    continue
                v = -e / np.sqrt(L2)
                cos_t = grid.direction[cand][ok] @ v
                n2 = liquid.index(grid.position[cand][ok]) ** 2
                den = 1 + g * g - 2 * g * cos_t
                hg = (1 - g * g) / (4 * np.pi * den * np.sqrt(den))
                tau = sig * (q + t[ok]) * ds / m
                out[i] += np.sum(2 / (np.pi * radius**2) * (1 - d2[ok] / radius**2) * grid.power[cand][ok]
                                 * hg * trans * np.exp(-tau) / n2)
    return out


def beam_core(beam: np.ndarray) -> np.ndarray:
    """The beam's brightest pixels: over half its 99.9th percentile (the core and its flanks)."""
    return beam > 0.5 * np.percentile(beam, 99.9)


def beam_core_rel_noise(a: np.ndarray, b: np.ndarray) -> float:
    """Relative noise of one render's beam core from two renders that differ only in ``render.seed``.

    Parameters
    ----------
    a, b : (H, W) arrays
        The beam radiance of the two renders.

    Returns
    -------
    float
        The sd of ``a - b`` over :func:`beam_core` of ``a``, divided by sqrt(2) (one render's
        share) and by the core's mean radiance.
    """
    core = beam_core(a)
    return float((a - b)[core].std() / np.sqrt(2) / a[core].mean())


def bench_render(config_path: str | None = None) -> dict:
    """Render figures of the default bouncing scene at 1280x800 (single and multiple scattering)."""
    import copy
    from pathlib import Path

    path = config_path or str(config.DEFAULT_CONFIG)
    cfg = config.load(path)
    cfg["camera"].update(width=1280, height=800)
    small = copy.deepcopy(cfg)
    small["camera"].update(width=64, height=40, fx=cfg["camera"]["fx"] / 20)
    render(small, progress=False)  # compile the kernels outside the timings
    out: dict = {"config": Path(path).name, "width": 1280, "height": 800,
                 "sub_rays": cfg["render"]["sub_rays"], "photon_spacing": ph.photon_spacing(cfg["render"])}
    t0 = time.perf_counter()
    a = render(cfg, progress=False)
    out["seconds_single_scatter"] = time.perf_counter() - t0
    out["single_scatter_stats"] = a["stats"]
    out["camera_ray_steps_per_s"] = a["stats"]["camera_ray_steps_per_s"]
    c2 = copy.deepcopy(cfg)
    c2["render"]["seed"] = cfg["render"]["seed"] + 100
    b = render(c2, progress=False)
    core = beam_core(a["beam"])
    out["beam_core_pixels"] = int(core.sum())
    out["beam_core_rel_noise"] = beam_core_rel_noise(a["beam"], b["beam"])
    cm = copy.deepcopy(cfg)
    cm["render"]["mode"] = "multiple"
    t0 = time.perf_counter()
    m = render(cm, progress=False)
    out["seconds_multiple_scatter"] = time.perf_counter() - t0
    out["photons_per_s"] = m["stats"]["photons_per_s"]
    out["multiple_scatter_stats"] = m["stats"]
    # gather: our Numba kernel vs a scipy cKDTree gather on the same 300 pixels near the beam
    scene, cam = a["scene"], a["camera"]
    rows, cols = np.nonzero(core)
    pick = np.linspace(0, len(rows) - 1, 300).astype(int)
    pix = np.column_stack([cols[pick], rows[pick]]).astype(float)
    liquid = scene.media[scene.box_medium[sc.LIQUID]]
    grid = beam_photon_grid(cfg, scene)
    args = gather_arguments(cfg, scene, cam, pix, grid)
    res = args[-2]
    t0 = time.perf_counter()
    _render_kernel(*args)
    t_ours = time.perf_counter() - t0
    t0 = time.perf_counter()
    base = _kdtree_gather(scene, cam, grid, pix, cfg["render"]["kernel_radius"], liquid.hg_g)
    t_base = time.perf_counter() - t0
    out["gather_seconds_per_pixel_numba"] = t_ours / len(pix)
    out["gather_seconds_per_pixel_ckdtree"] = t_base / len(pix)
    out["gather_ratio_vs_ckdtree"] = t_base / t_ours
    out["gather_max_rel_diff_vs_ckdtree"] = float(np.max(np.abs(res[:, 0] - base)) / np.max(base))
    return out

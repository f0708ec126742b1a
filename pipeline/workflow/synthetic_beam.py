"""Synthetic images with known truth for the extraction and calibration stages.

Used by the tests and by :func:`pipeline.measure.centerline.bench_extract`, so that both measure the same
thing.  Everything is drawn from analytic geometry:

* a laser beam along a chain of parabolic arcs that bounce off the tank bottom (the shape of the
  beam in a stratified sugar tank, Ambrosini et al. 1997; DESIGN.md "The experiment"), rendered as
  the line integral of a 2-D Gaussian along the curve, each sample integrated exactly over the
  pixel area (erf), so the cross-section is Gaussian with the requested sigma and its centre is
  the analytic curve (up to a curvature shift of ~kappa*sigma^2/2 < 0.01 px for these scenes);
* photo-like versions: ambient background gradient, distractors a real photo has, Poisson shot
  noise + read noise on a Bayer (RGGB) mosaic, clipping at full well, OpenCV demosaicing, sRGB
  encoding and JPEG compression;
* ChArUco board and ArUco marker views through a known pinhole camera with lens distortion,
  rendered by a per-pixel inverse map (undistort each output pixel, intersect its ray with the
  board plane, sample the board texture with cv2.remap), supersampled 2x for anti-aliasing.

Pixel convention: OpenCV's, the centre of pixel (col, row) is at (col, row).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from numba import njit

from ..imageio import linear_to_srgb
from ..optics.camera import Camera


# -- the beam -----------------------------------------------------------------------------------
@dataclass
class BeamScene:
    """A bouncing beam and the photo's distractors, in pixels of a ``width`` x ``height`` image.

    The beam enters horizontally at ``entry`` (the apex of the first arc), falls along
    ``y = bottom_y - h + k (x - x_apex)^2`` to the bottom line, reflects, and each following arc
    reaches ``restitution**2`` of the previous apex height; the whole drawing is rotated by
    ``roll_deg`` about the image centre (a camera that is not perfectly level).
    """

    width: int = 1600
    height: int = 1000
    entry: tuple[float, float] = (120.3, 430.6)
    bottom_y: float = 820.4
    k: float = 0.0022
    restitution: float = 0.9
    x_end: float = 1540.0
    roll_deg: float = 1.5
    sigma: float = 2.0
    amplitude: float = 0.5
    color: tuple[float, float, float] = (0.08, 1.0, 0.12)
    attenuation_px: float = 8000.0
    beam: bool = True
    # photo-like extras (multiples of the scene scale where they are lengths)
    surface_y: float = 330.0
    glass_x: tuple[float, float] = (100.0, 1560.0)
    ghost_offset: tuple[float, float] = (0.0, -24.0)
    ghost_ratio: float = 0.12
    glow_sigma: float = 7.0
    glow_amplitude: float = 0.7
    spot_sigma: float = 5.0
    spot_amplitude: float = 6.0
    marker_size: float = 90.0

    def scaled(self, factor: float, sigma: float | None = None) -> "BeamScene":
        """The same scene drawn on an image ``factor`` times larger (e.g. 24 MP from 1.6 MP)."""
        f = float(factor)
        return replace(
            self, width=int(round(self.width * f)), height=int(round(self.height * f)),
            entry=(self.entry[0] * f, self.entry[1] * f), bottom_y=self.bottom_y * f, k=self.k / f,
            x_end=self.x_end * f, sigma=self.sigma * f if sigma is None else sigma,
            attenuation_px=self.attenuation_px * f, surface_y=self.surface_y * f,
            glass_x=(self.glass_x[0] * f, self.glass_x[1] * f),
            ghost_offset=(self.ghost_offset[0] * f, self.ghost_offset[1] * f),
            glow_sigma=self.glow_sigma * f, spot_sigma=self.spot_sigma * f, marker_size=self.marker_size * f)

    # geometry ----------------------------------------------------------------------------------
    def _rotate(self, pts: np.ndarray) -> np.ndarray:
        c = np.array([(self.width - 1) / 2.0, (self.height - 1) / 2.0])
        a = math.radians(self.roll_deg)
        R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        return (np.asarray(pts, float) - c) @ R.T + c

    def arcs(self, dx: float = 0.05) -> list[np.ndarray]:
        """The beam as a list of polylines (one per arc, in beam order), rotated, px."""
        x0, y0 = self.entry
        h = self.bottom_y - y0
        out = []
        x_start, apex, first = x0, x0, True
        while x_start < self.x_end and h > 1.0:
            a = math.sqrt(h / self.k)
            if first:
                x_stop = x0 + a
            else:
                apex = x_start + a
                x_stop = x_start + 2 * a
            xs = np.arange(x_start, min(x_stop, self.x_end), dx)
            xs = np.append(xs, min(x_stop, self.x_end))
            ys = self.bottom_y - h + self.k * (xs - apex) ** 2
            out.append(self._rotate(np.column_stack([xs, ys])))
            x_start, first = x_stop, False
            h *= self.restitution ** 2
        return out

    def truth(self) -> np.ndarray:
        """The true centerline as one dense polyline in beam order, px."""
        arcs = self.arcs()
        return np.vstack([arcs[0]] + [a[1:] for a in arcs[1:]])

    def bounce_points(self) -> np.ndarray:
        """Pixel positions where the beam hits the bottom, shape (n, 2)."""
        return np.array([a[-1] for a in self.arcs()[:-1]]).reshape(-1, 2)


def _resample(poly: np.ndarray, ds: float) -> np.ndarray:
    seg = np.hypot(*np.diff(poly, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(2, int(math.ceil(s[-1] / ds)) + 1)
    t = np.linspace(0.0, s[-1], n)
    return np.column_stack([np.interp(t, s, poly[:, 0]), np.interp(t, s, poly[:, 1])])


@njit(cache=True)
def _splat_line(img, pts, weights, sigma):
    """Add Gaussian splats (exact pixel-area integrals, separable erf) at ``pts``."""
    h, w = img.shape
    r = int(math.ceil(4.5 * sigma)) + 1
    c = 1.0 / (math.sqrt(2.0) * sigma)
    norm = sigma * math.sqrt(math.pi / 2.0)
    ex = np.empty(2 * r + 2)
    ey = np.empty(2 * r + 2)
    for k in range(pts.shape[0]):
        px, py = pts[k, 0], pts[k, 1]
        ix, iy = int(math.floor(px + 0.5)), int(math.floor(py + 0.5))
        for j in range(2 * r + 2):
            ex[j] = math.erf(((ix - r + j - 0.5) - px) * c)
            ey[j] = math.erf(((iy - r + j - 0.5) - py) * c)
        wk = weights[k]
        for jy in range(2 * r + 1):
            yy = iy - r + jy
            if yy < 0 or yy >= h:
                continue
            gy = (ey[jy + 1] - ey[jy]) * norm
            for jx in range(2 * r + 1):
                xx = ix - r + jx
                if xx < 0 or xx >= w:
                    continue
                img[yy, xx] += wk * gy * (ex[jx + 1] - ex[jx]) * norm


def draw_curve(img: np.ndarray, poly: np.ndarray, sigma: float, amplitude, ds: float = 0.2,
               attenuation: float = np.inf) -> None:
    """Add a line with Gaussian cross-section (peak ``amplitude``) along ``poly`` into ``img`` (H, W).

    The line integral of a unit 2-D Gaussian along a straight line has the cross-section
    ``sqrt(2 pi) sigma exp(-d^2 / 2 sigma^2)``, hence the weight ``amplitude ds / (sqrt(2 pi) sigma)``
    per sample; each sample is integrated over the pixel area, so the result is the pixel-averaged
    radiance of an ideal Gaussian beam.
    """
    pts = _resample(np.asarray(poly, float), ds)
    s = np.arange(len(pts)) * ds
    wgt = amplitude * ds / (math.sqrt(2 * math.pi) * sigma) * np.exp(-s / attenuation)
    _splat_line(img, np.ascontiguousarray(pts), np.ascontiguousarray(wgt), sigma)


def _blob(img: np.ndarray, center, sigma: float, amplitude: float) -> None:
    h, w = img.shape
    r = int(4 * sigma) + 2
    x0, y0 = int(center[0]), int(center[1])
    ys, xs = np.mgrid[max(0, y0 - r):min(h, y0 + r + 1), max(0, x0 - r):min(w, x0 + r + 1)]
    img[ys, xs] += amplitude * np.exp(-((xs - center[0]) ** 2 + (ys - center[1]) ** 2) / (2 * sigma ** 2))


def render_clean(scene: BeamScene, background: float = 0.004) -> tuple[np.ndarray, np.ndarray]:
    """A noiseless linear render: the beam on a dark, faintly graded background.

    Returns
    -------
    image : ndarray, float32, (H, W, 3), linear RGB
    truth : ndarray, (M, 2), the true centerline polyline, px
    """
    H, W = scene.height, scene.width
    beam = np.zeros((H, W), np.float64)
    if scene.beam:
        for arc in _beam_arcs_continuous(scene):
            draw_curve(beam, arc, scene.sigma, scene.amplitude, attenuation=scene.attenuation_px)
    yy, xx = np.mgrid[0:H, 0:W]
    bg = background * (1.0 + 0.5 * xx / W - 0.3 * yy / H)
    img = np.stack([bg + c * beam for c in scene.color], axis=-1)
    return img.astype(np.float32), scene.truth()


def _beam_arcs_continuous(scene: BeamScene) -> list[np.ndarray]:
    # One polyline for the whole beam, so attenuation runs on across bounces and the splats at a
    # bounce are the sum of the incoming and the outgoing arc (light intensities add).
    return [scene.truth()]


def _aruco_texture(dict_name: str, marker_id: int, size_px: int) -> np.ndarray:
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dict_name))
    return cv2.aruco.generateImageMarker(d, marker_id, size_px, borderBits=1)


def marker_layout(scene: BeamScene) -> list[tuple[int, np.ndarray]]:
    """ArUco marker ids and their image corner positions (TL, TR, BR, BL) for the photo scene."""
    s = scene.marker_size
    W, H = scene.width, scene.height
    m = 0.04 * W
    tl = [(m, m), (W - m - s, m), (W - m - s, H - m - s), (m, H - m - s)]
    out = []
    for i, (x, y) in enumerate(tl):
        out.append((i + 3, np.array([[x, y], [x + s, y], [x + s, y + s], [x, y + s]], float)))
    return out


def render_photo_linear(scene: BeamScene, distractors: bool = True, exposure: float = 1.0,
                        ambient: float = 0.05) -> np.ndarray:
    """Linear scene radiance (before the sensor) with ambient light and a photo's distractors.

    Distractors: the liquid surface line, the glass edges of the end walls and the bottom, a faint
    ghost copy of the beam (reflection in the front glass), a glow at each bounce, a saturated
    entry spot, and four ArUco markers (DICT_4X4_50, ids 3..6) on white card.
    """
    H, W = scene.height, scene.width
    col = np.asarray(scene.color, float)
    beam = np.zeros((H, W))
    glowing = np.zeros((H, W))
    if scene.beam:
        draw_curve(beam, scene.truth(), scene.sigma, scene.amplitude, attenuation=scene.attenuation_px)
    yy, xx = np.mgrid[0:H, 0:W]
    amb = ambient * (1.0 + 0.8 * xx / W) * (1.0 - 0.4 * yy / H)
    img = np.stack([amb * 0.95, amb, amb * 1.05], axis=-1)
    if distractors:
        f = scene.width / 1600.0
        lines = np.zeros((H, W))
        tinted = np.zeros((H, W))
        y_s = scene.surface_y
        draw_curve(lines, scene._rotate(np.array([[0.03 * W, y_s], [0.97 * W, y_s]])), 1.5 * f, 0.5)
        for xg in scene.glass_x:
            draw_curve(tinted, scene._rotate(np.array([[xg, 0.25 * H], [xg, scene.bottom_y + 60 * f]])), 1.2 * f, 0.25)
        for yb in (scene.bottom_y + 3.0 * f, scene.bottom_y + 45.0 * f):
            draw_curve(tinted, scene._rotate(np.array([[0.03 * W, yb], [0.97 * W, yb]])), 1.2 * f, 0.25)
        if scene.beam:
            ghost = scene.truth() + np.asarray(scene.ghost_offset)
            draw_curve(beam, ghost, 1.3 * scene.sigma, scene.ghost_ratio * scene.amplitude,
                       attenuation=scene.attenuation_px)
        for b in scene.bounce_points():
            _blob(glowing, b, scene.glow_sigma, scene.glow_amplitude)
        _blob(glowing, scene._rotate(np.array([scene.entry]))[0], scene.spot_sigma, scene.spot_amplitude)
        # the surface line reflects room light (white); glass edges glow a little in laser light
        img += lines[..., None] * np.array([0.9, 1.0, 0.95])
        img += tinted[..., None] * np.array([0.55, 1.0, 0.55])
        img += glowing[..., None] * np.array([0.25, 1.0, 0.3])
    img += beam[..., None] * col
    if distractors:
        for mid, corners in marker_layout(scene):
            tex = _aruco_texture("DICT_4X4_50", mid, 600).astype(np.float64) / 255.0
            card = np.pad(tex, 150, constant_values=1.0)  # white card: 25 % margin on each side
            n = int(round(1.5 * scene.marker_size))
            small = cv2.resize(card, (n, n), interpolation=cv2.INTER_AREA)
            src = np.float32([[-0.5, -0.5], [n - 0.5, -0.5], [n - 0.5, n - 0.5], [-0.5, n - 0.5]])
            c = corners.mean(axis=0)
            dst = ((corners - c) * 1.5 + c).astype(np.float32)
            Hm = cv2.getPerspectiveTransform(src, dst)
            warped = cv2.warpPerspective(small, Hm, (W, H), flags=cv2.INTER_LINEAR, borderValue=-1.0)
            inside = cv2.warpPerspective(np.ones_like(small), Hm, (W, H), flags=cv2.INTER_LINEAR, borderValue=0.0)
            alpha = np.clip(inside, 0.0, 1.0)[..., None]
            albedo = 0.02 + 0.33 * np.clip(warped, 0.0, 1.0)  # black ink and white card, linear
            img = img * (1 - alpha) + alpha * albedo[..., None] * np.ones(3)
    return (img * exposure).astype(np.float32)


def sensor(linear: np.ndarray, rng: np.random.Generator, full_well: float = 3000.0,
           read_noise: float = 4.0, bayer: bool = True, jpeg_quality: int | None = 70) -> bytes | np.ndarray:
    """Camera model: RGGB mosaic, Poisson shot + Gaussian read noise (electrons), clip at full well,
    OpenCV bilinear demosaic, sRGB encoding to 8 bit and JPEG compression.

    Returns
    -------
    bytes or ndarray
        The JPEG file's bytes when ``jpeg_quality`` is given, else the 8-bit sRGB RGB array.
    """
    H, W, _ = linear.shape
    if bayer:
        mosaic = np.empty((H, W))
        mosaic[0::2, 0::2] = linear[0::2, 0::2, 0]
        mosaic[0::2, 1::2] = linear[0::2, 1::2, 1]
        mosaic[1::2, 0::2] = linear[1::2, 0::2, 1]
        mosaic[1::2, 1::2] = linear[1::2, 1::2, 2]
        e = rng.poisson(np.clip(mosaic, 0, None) * full_well) + rng.normal(0.0, read_noise, mosaic.shape)
        raw = np.clip(e / full_well, 0.0, 1.0)
        rgb = cv2.demosaicing(np.round(raw * 65535).astype(np.uint16), cv2.COLOR_BayerRGGB2RGB) / 65535.0
    else:
        e = rng.poisson(np.clip(linear, 0, None) * full_well) + rng.normal(0.0, read_noise, linear.shape)
        rgb = np.clip(e / full_well, 0.0, 1.0)
    srgb8 = np.round(linear_to_srgb(rgb) * 255.0).astype(np.uint8)
    if jpeg_quality is None:
        return srgb8
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(srgb8, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    assert ok
    return buf.tobytes()


def photo_jpeg(scene: BeamScene, seed: int = 1, quality: int = 70, exposure: float = 1.0,
               distractors: bool = True) -> tuple[bytes, np.ndarray]:
    """A photo-like JPEG of ``scene`` (saturated core when ``amplitude * exposure > 1``) and its truth."""
    rng = np.random.default_rng(seed)
    lin = render_photo_linear(scene, distractors=distractors, exposure=exposure)
    return sensor(lin, rng, jpeg_quality=quality), scene.truth()


def photo_scene(scale: float = 1.0) -> BeamScene:
    """The photo-like test scene: the default geometry with a beam whose core saturates (3x full scale)."""
    sc = BeamScene(amplitude=3.0)
    return sc if scale == 1.0 else sc.scaled(scale)


def visible_truth(scene: BeamScene, exposure: float = 1.0, distractors: bool = True, full_well: float = 3000.0,
                  read_noise: float = 4.0, match_px: float = 1.0, half_len_px: float = 1.5,
                  resolution_px: float = 1.0) -> np.ndarray:
    """Which stretches of the true centerline a photo of ``scene`` (:func:`photo_jpeg`) shows at all.

    Where the laser channel is clipped over the beam's whole cross-section (the core of the
    saturated entry spot), the image holds no trace of where the beam runs, and no extractor can
    recover it; such a stretch is not part of the visible length.  The criterion is the
    Cramer-Rao bound on the beam's perpendicular position at each true point, from the unclipped
    pixels within ``half_len_px`` along the beam (an extractor's window) and everything else in
    the image known: Poisson + read noise of the sensor model, the derivative of the beam's own
    radiance with respect to a shift along the normal.  A point is visible when that bound is at
    most ``match_px`` (the completeness criterion's match distance).  Knowing everything else
    makes the bound optimistic, so a point is only ever left out when even an ideal extractor
    could not place it within the match distance.  Clipping is taken on the linear radiance
    (each photosite clips at full well; demosaicing and JPEG are left out), noise as for a green
    photosite at every pixel (again optimistic).

    Returns
    -------
    ndarray of bool, one per vertex of ``scene.truth()``
        Evaluated at the centres of ``resolution_px`` bins of arc length (those of
        :func:`compare_to_truth`); each vertex takes its bin's value.
    """
    truth = scene.truth()
    st = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(truth, axis=0).T))])
    nb = int(math.ceil(st[-1] / resolution_px))
    if not scene.beam:
        return np.zeros(len(truth), bool)
    ch = int(np.argmax(scene.color))  # the laser's own channel
    lin = render_photo_linear(scene, distractors=distractors, exposure=exposure)[..., ch].astype(np.float64)
    beam = np.zeros(lin.shape)
    draw_curve(beam, truth, scene.sigma, scene.amplitude, attenuation=scene.attenuation_px)
    beam *= scene.color[ch] * exposure
    gy, gx = np.gradient(beam)
    var = np.maximum(lin, 0.0) / full_well + (read_noise / full_well) ** 2
    unclipped = lin < 1.0
    H, W = lin.shape
    r = int(math.ceil(4.0 * scene.sigma + half_len_px)) + 1
    vis_bin = np.ones(nb, bool)
    sc = (np.arange(nb) + 0.5) * resolution_px
    px, py = np.interp(sc, st, truth[:, 0]), np.interp(sc, st, truth[:, 1])
    span = 2.0 * scene.sigma
    tx = np.interp(np.minimum(sc + span, st[-1]), st, truth[:, 0]) - np.interp(np.maximum(sc - span, 0.0), st, truth[:, 0])
    ty = np.interp(np.minimum(sc + span, st[-1]), st, truth[:, 1]) - np.interp(np.maximum(sc - span, 0.0), st, truth[:, 1])
    tn = np.hypot(tx, ty)
    for b in range(nb):
        t = np.array([tx[b], ty[b]]) / tn[b]
        n = np.array([-t[1], t[0]])
        x0, y0 = int(round(px[b])), int(round(py[b]))
        ya, yb, xa, xb = max(0, y0 - r), min(H, y0 + r + 1), max(0, x0 - r), min(W, x0 + r + 1)
        if ya >= yb or xa >= xb:
            vis_bin[b] = False
            continue
        yy, xx = np.mgrid[ya:yb, xa:xb]
        u = (xx - px[b]) * t[0] + (yy - py[b]) * t[1]
        m = (np.abs(u) <= half_len_px) & unclipped[ya:yb, xa:xb]
        dm = gx[ya:yb, xa:xb] * n[0] + gy[ya:yb, xa:xb] * n[1]
        info = float(np.sum(dm[m] ** 2 / var[ya:yb, xa:xb][m]))
        vis_bin[b] = info > 0 and 1.0 / math.sqrt(info) <= match_px
    return vis_bin[np.clip((st / resolution_px).astype(int), 0, nb - 1)]


# -- truth comparison ----------------------------------------------------------------------------
def distance_to_polyline(points: np.ndarray, poly: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Perpendicular distance of each point to a dense polyline, and the arc position of the foot.

    Exact point-to-segment distances over the segments near each point (KD-tree on vertices).
    """
    from scipy.spatial import cKDTree
    points = np.asarray(points, float).reshape(-1, 2)
    poly = np.asarray(poly, float)
    seg = np.diff(poly, axis=0)
    seglen = np.hypot(seg[:, 0], seg[:, 1])
    s0 = np.concatenate([[0.0], np.cumsum(seglen)])
    tree = cKDTree(poly)
    k = min(8, len(poly))
    _, idx = tree.query(points, k=k)
    idx = np.atleast_2d(idx)
    best = np.full(len(points), np.inf)
    best_s = np.zeros(len(points))
    for col in range(idx.shape[1]):
        for off in (-1, 0):
            j = np.clip(idx[:, col] + off, 0, len(seg) - 1)
            a = poly[j]
            d = seg[j]
            L2 = np.maximum(seglen[j] ** 2, 1e-300)
            t = np.clip(np.einsum("ij,ij->i", points - a, d) / L2, 0.0, 1.0)
            foot = a + t[:, None] * d
            dist = np.hypot(*(points - foot).T)
            upd = dist < best
            best[upd] = dist[upd]
            best_s[upd] = s0[j[upd]] + t[upd] * seglen[j[upd]]
    return best, best_s


def compare_to_truth(xy: np.ndarray, truth: np.ndarray, match_px: float = 1.0,
                     resolution_px: float = 1.0, visible: np.ndarray | None = None) -> dict:
    """Figures of merit of an extracted centerline against the true polyline.

    Parameters
    ----------
    xy : ndarray, (N, 2)
        Extracted points (the ones reported as valid), in beam order.
    truth : ndarray, (M, 2)
        True centerline.
    match_px : float
        A point farther than this from the truth is a false point; consecutive false points (at
        most 2 px apart) form a false segment whose length is measured along the extracted curve.
    resolution_px : float
        Bin width along the true curve for the completeness count.
    visible : ndarray of bool, optional
        Per vertex of ``truth``: whether the image shows it (:func:`visible_truth`); bins
        without a visible vertex are left out of the completeness count.  Default: all visible.

    Returns
    -------
    dict
        ``rms_px`` (RMS perpendicular distance over matched points), ``completeness`` (fraction
        of the true visible length, in bins of ``resolution_px``, that has a matched point
        within ``match_px``; sampling at 1 px steps fills each bin), ``max_false_segment_px``,
        ``n_points``, ``n_false``, ``true_length_px``, ``visible_length_px``.
    """
    xy = np.asarray(xy, float).reshape(-1, 2)
    seg = np.hypot(*np.diff(truth, axis=0).T)
    total = float(seg.sum())
    nb = int(math.ceil(total / resolution_px))
    vis = np.ones(nb, bool)
    if visible is not None:
        vis[:] = False
        s_v = np.concatenate([[0.0], np.cumsum(seg)])[np.asarray(visible, bool)]
        vis[np.clip((s_v / resolution_px).astype(int), 0, nb - 1)] = True
    visible_len = float(min(vis.sum() * resolution_px, total))
    if len(xy) == 0:
        return {"rms_px": float("nan"), "completeness": 0.0, "max_false_segment_px": 0.0,
                "n_points": 0, "n_false": 0, "true_length_px": total, "visible_length_px": visible_len}
    d, s = distance_to_polyline(xy, truth)
    ok = d <= match_px
    covered = np.zeros(nb, bool)
    # a matched point covers the bins within half a sampling step on either side
    for lo_off in (-0.5, 0.0, 0.5):
        b = np.clip(((s[ok] + lo_off * resolution_px) / resolution_px).astype(int), 0, nb - 1)
        covered[b] = True
    step = np.concatenate([[0.0], np.hypot(*np.diff(xy, axis=0).T)])
    max_false, run = 0.0, 0.0
    # a false segment is a run of consecutive false points spaced like the sampling (<= 2 px); a
    # jump (over points left out as invalid) ends the run
    for i in range(len(xy)):
        if not ok[i]:
            run += step[i] if i > 0 and not ok[i - 1] and step[i] <= 2.0 else 1.0
            max_false = max(max_false, run)
        else:
            run = 0.0
    return {"rms_px": float(np.sqrt(np.mean(d[ok] ** 2))) if ok.any() else float("nan"),
            "completeness": float(covered[vis].mean()) if vis.any() else 0.0,
            "max_false_segment_px": float(max_false), "n_points": int(len(xy)), "n_false": int((~ok).sum()),
            "true_length_px": total, "visible_length_px": visible_len}


# -- calibration targets -------------------------------------------------------------------------
@dataclass
class PlaneTexture:
    """A planar texture: pixel (col, row) centre at ``origin + (col+0.5)/ppm * u + (row+0.5)/ppm * v``."""

    image: np.ndarray
    ppm: float
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    u: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0]))
    v: np.ndarray = field(default_factory=lambda: np.array([0.0, 1.0, 0.0]))


def _pixel_grid_normalized(cam: Camera, supersample: int) -> np.ndarray:
    """Undistorted normalised coordinates of the sub-pixel sample grid, (h*ss, w*ss, 2)."""
    ss = supersample
    off = (np.arange(ss) + 0.5) / ss - 0.5
    xs = (np.arange(cam.width)[:, None] + off[None, :]).ravel()
    ys = (np.arange(cam.height)[:, None] + off[None, :]).ravel()
    gx, gy = np.meshgrid(xs, ys)
    # fixed-point undistortion converges linearly at a rate ~ the distortion's slope (~0.1 here):
    # 20 iterations reach ~1e-12 px, the 100 of Camera.normalized are not needed for a picture
    pts = np.column_stack([gx.ravel(), gy.ravel()]).reshape(-1, 1, 2)
    xn = cv2.undistortPoints(pts, cam.K, cam.dist, criteria=(cv2.TERM_CRITERIA_COUNT, 20, 0.0)).reshape(-1, 2)
    return xn.reshape(len(ys), len(xs), 2)


def render_plane(cam: Camera, tex: PlaneTexture, background: float = 0.35, supersample: int = 2,
                 grid: np.ndarray | None = None) -> np.ndarray:
    """Render a planar texture seen by ``cam`` (lens distortion included) by a per-pixel inverse map.

    Each output sample's pixel is undistorted to a ray, the ray is intersected with the texture's
    plane, and the texture is sampled there (cv2.remap, bilinear); ``supersample`` x
    ``supersample`` samples per pixel are averaged (INTER_AREA), which anti-aliases the edges.
    Returns a float32 image in [0, 1] (texture values; ``background`` off the plane).
    """
    if grid is None:
        grid = _pixel_grid_normalized(cam, supersample)
    R, t = cam.R, cam.tvec
    # plane point X = O + a u + b v; in the camera frame R X + t = (R O + t) + a R u + b R v, so the
    # ray (x, y, 1) meets it where (a, b, 1) ~ M^-1 (x, y, 1), M = [R u, R v, R O + t]
    Oc, uc, vc = R @ tex.origin + t, R @ tex.u, R @ tex.v
    Minv = np.linalg.inv(np.column_stack([uc, vc, Oc]))
    x, y = grid[..., 0], grid[..., 1]
    lam = Minv[2, 0] * x + Minv[2, 1] * y + Minv[2, 2]
    valid = lam > 1e-12
    inv = np.where(valid, 1.0 / np.where(valid, lam, 1.0), 0.0)
    a = np.where(valid, (Minv[0, 0] * x + Minv[0, 1] * y + Minv[0, 2]) * inv, -1e6)
    b = np.where(valid, (Minv[1, 0] * x + Minv[1, 1] * y + Minv[1, 2]) * inv, -1e6)
    mapx = (a * tex.ppm - 0.5).astype(np.float32)
    mapy = (b * tex.ppm - 0.5).astype(np.float32)
    img = tex.image.astype(np.float32)
    if img.max() > 1.5:
        img = img / 255.0
    out = cv2.remap(img, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=float(background))
    if supersample > 1:
        out = cv2.resize(out, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
    return out


def charuco_texture(board: "cv2.aruco.CharucoBoard", ppm: float, margin_squares: float = 0.5) -> PlaneTexture:
    """A ChArUco board image in board coordinates (x right, y down, metres) with a white margin.

    ``ppm`` is rounded so that a square is a whole number of texels: ``generateImage`` rounds each
    square's edges to whole texels, which with fractional squares put the corners up to half a
    texel off the board's geometry (0.12 px rms, -0.06 px mean in the views of
    :func:`charuco_views`) and biased a calibration from them (cx by +4.5 px, 2.8 of its standard
    errors, and p2 by 6).
    """
    sx, sy = board.getChessboardSize()
    L = board.getSquareLength()
    ppm = max(round(ppm * L), 1) / L
    w, h = int(round(sx * L * ppm)), int(round(sy * L * ppm))
    core = board.generateImage((w, h), marginSize=0, borderBits=1)
    m = int(round(margin_squares * L * ppm))
    img = np.pad(core, m, constant_values=255)
    return PlaneTexture(img, ppm, origin=np.array([-m / ppm, -m / ppm, 0.0]))


def charuco_views(board: "cv2.aruco.CharucoBoard", K: np.ndarray, dist: np.ndarray, size: tuple[int, int],
                  n_views: int = 12, seed: int = 0, noise: float = 0.01, blur: float = 0.6) -> tuple[list[np.ndarray], list[tuple[np.ndarray, np.ndarray]]]:
    """Synthetic 8-bit grey photos of ``board`` from varied poses through a known lens.

    Returns the images and the true (rvec, tvec) of each view.
    """
    rng = np.random.default_rng(seed)
    W, H = size
    sx, sy = board.getChessboardSize()
    L = board.getSquareLength()
    bw, bh = sx * L, sy * L
    cam0 = Camera(K, dist, np.zeros(3), np.zeros(3), W, H)
    grid = _pixel_grid_normalized(cam0, 2)
    f = K[0, 0]
    # distance at which the board fills ~75 % of the image width
    Z = f * bw / (0.75 * W)
    tex = charuco_texture(board, ppm=2.5 * f / Z)
    images, poses = [], []
    centre = np.array([bw / 2, bh / 2, 0.0])
    for i in range(n_views):
        tilt_x = rng.uniform(-0.6, 0.6)
        tilt_y = rng.uniform(-0.6, 0.6)
        roll = rng.uniform(-0.4, 0.4)
        Rb = cv2.Rodrigues(np.array([tilt_x, tilt_y, roll]))[0]
        # place the board centre at a point of the image spread over the frame
        u = rng.uniform(0.3, 0.7) * W
        v = rng.uniform(0.3, 0.7) * H
        z = Z * rng.uniform(0.9, 1.3)
        ray = np.linalg.solve(K, np.array([u, v, 1.0]))
        t = ray * z - Rb @ centre
        rvec = cv2.Rodrigues(Rb)[0].ravel()
        cam = Camera(K, dist, rvec, t, W, H)
        img = render_plane(cam, tex, background=0.35, grid=grid)
        if blur > 0:
            img = cv2.GaussianBlur(img, (0, 0), blur)
        img = 0.1 + 0.8 * img + rng.normal(0.0, noise, img.shape)
        images.append(np.clip(np.round(img * 255), 0, 255).astype(np.uint8))
        poses.append((rvec, t))
    return images, poses


def marker_plane_scene(cam: Camera, markers: list[dict], dictionary: str = "DICT_4X4_50",
                       plane_y: float = -0.005, extent=((0.0, 0.4), (-0.02, 0.14)), ppm: float = 8000.0,
                       seed: int = 0, noise: float = 0.01) -> np.ndarray:
    """Grey photo of ArUco markers on the plane ``y = plane_y`` (the front glass's outer face).

    ``markers`` items have ``id``, ``center`` (x, y, z; y is ignored) and ``size`` (m); a marker's
    image x runs along +x and its image up along +z, seen from -y.  Returns uint8 (H, W).
    """
    (x0, x1), (z0, z1) = extent
    w, h = int(round((x1 - x0) * ppm)), int(round((z1 - z0) * ppm))
    tex = np.full((h, w), 1.0, np.float32)
    for m in markers:
        npx = int(round(m["size"] * ppm))
        mk = _aruco_texture(dictionary, int(m["id"]), npx).astype(np.float32) / 255.0
        cx = (m["center"][0] - x0) * ppm - 0.5
        cz = (z1 - m["center"][2]) * ppm - 0.5
        c0, r0 = int(round(cx - npx / 2 + 0.5)), int(round(cz - npx / 2 + 0.5))
        tex[r0:r0 + npx, c0:c0 + npx] = mk
    # texture rows run down = -z; origin is the top-left corner (x0, plane_y, z1)
    pt = PlaneTexture(tex, ppm, origin=np.array([x0, plane_y, z1]), u=np.array([1.0, 0.0, 0.0]),
                      v=np.array([0.0, 0.0, -1.0]))
    img = render_plane(cam, pt, background=0.3)
    img = cv2.GaussianBlur(img, (0, 0), 0.6)
    rng = np.random.default_rng(seed)
    img = 0.1 + 0.8 * img + rng.normal(0.0, noise, img.shape)
    return np.clip(np.round(img * 255), 0, 255).astype(np.uint8)


def marker_corners_world(center, size: float, plane_y: float | None = None) -> np.ndarray:
    """World corners (TL, TR, BR, BL, ArUco order) of a marker on a plane of constant y seen from -y."""
    cx, cy, cz = center
    y = cy if plane_y is None else plane_y
    s = size / 2.0
    return np.array([[cx - s, y, cz + s], [cx + s, y, cz + s], [cx + s, y, cz - s], [cx - s, y, cz - s]])

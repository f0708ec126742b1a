"""Step 5, path: the beam's predicted entry and region, and the linking of segments into one ordered curve
(continuations and bounce corners), extended into spots and along open ends."""

from __future__ import annotations

import math

import numpy as np

from ...errors import InputError, NoBeamError
from ...optics.camera import Camera, camera_from_config
from .result import Candidate, Centerline
from .ridges import _arc, _end_dir


# =================================================================================================
# the entry point predicted from the config
# =================================================================================================
def predict_entry(config: dict, camera: Camera | None = None) -> tuple[np.ndarray, np.ndarray] | None:
    """Entry pixel and image direction of the beam; see :func:`predict_beam_geometry`."""
    g = predict_beam_geometry(config, camera)
    return None if g is None else (g["entry_px"], g["entry_dir"])


def predict_beam_geometry(config: dict, camera: Camera | None = None, n_edge: int = 12) -> dict | None:
    """Pixel where the laser enters the liquid, and the beam's unit direction there, in the image.

    The laser ray is taken straight up to the inner face of the tank (the glass wall shifts an
    oblique ray by less than a millimetre; the liquid's gradient only starts bending it inside),
    and the point just inside the liquid is projected through the front glass and the liquid
    with the refracting projection of :func:`pipeline.render.truth.project_refracted` (a pinhole
    projection ignores that the camera looks through ~5 cm of liquid and misses by ~10 px on the
    shipped scenes); the pinhole projection is the fallback when that fails.

    Parameters
    ----------
    config : dict
        A full validated config (``laser``, ``tank``, ``camera``; ``medium`` for the refraction).
    camera : Camera, optional
        The camera to use instead of ``camera_from_config(config['camera'])`` (e.g. a marker pose).

    The beam stays in the vertical plane through the laser ray (the liquid is stratified in
    height, so its index gradient is vertical), inside the liquid: the image of that plane's
    liquid rectangle is where the main beam can be; reflections of it in the end walls and the
    surface lie outside.

    Returns
    -------
    dict or None
        ``entry_px``, ``entry_dir`` (unit) and ``region`` ((k, 2) polygon, px, the image of the
        laser plane's liquid rectangle); None when the config lacks a laser, a tank or a camera,
        or the laser misses the tank.
    """
    try:
        las, tank = config["laser"], config["tank"]
        cam = camera if camera is not None else camera_from_config(config["camera"])
        o = np.asarray(las["position"], float)
        d = np.asarray(las["direction"], float)
        d = d / np.linalg.norm(d)
        lo = np.zeros(3)
        hi = np.array([tank["inner_length"], tank["inner_width"], tank["liquid_height"]], float)
    except (KeyError, TypeError, ValueError, InputError):
        return None
    # slab intersection of the straight laser ray with the liquid box
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - o) / d, (hi - o) / d
    tmin = np.nanmax(np.minimum(t1, t2))
    tmax = np.nanmin(np.maximum(t1, t2))
    if not (np.isfinite(tmin) and tmax > max(tmin, 0.0)):
        return None
    t_in = max(tmin, 0.0)
    step = min(2e-3, 0.25 * (tmax - t_in))
    X = [o + (t_in + 1e-5) * d, o + (t_in + step) * d]
    # the laser plane's liquid rectangle, 0.1 mm inside, its outline sampled along each edge
    region_pts = []
    dh = np.array([d[0], d[1], 0.0])
    if np.hypot(dh[0], dh[1]) > 1e-9:
        dh /= np.linalg.norm(dh)
        o2, lo2, hi2 = o[:2], lo[:2], hi[:2]
        with np.errstate(divide="ignore", invalid="ignore"):
            a1, a2 = (lo2 - o2) / dh[:2], (hi2 - o2) / dh[:2]
        s0, s1 = np.nanmax(np.minimum(a1, a2)) + 1e-4, np.nanmin(np.maximum(a1, a2)) - 1e-4
        z0, z1 = 1e-4, hi[2] - 1e-4
        if np.isfinite(s0) and np.isfinite(s1) and s1 > s0:
            u = np.linspace(0.0, 1.0, n_edge, endpoint=False)
            for (sa, za), (sb, zb) in (((s0, z0), (s1, z0)), ((s1, z0), (s1, z1)), ((s1, z1), (s0, z1)),
                                       ((s0, z1), (s0, z0))):
                for w in u:
                    sv, zv = sa + w * (sb - sa), za + w * (zb - za)
                    region_pts.append(np.array([o[0] + sv * dh[0], o[1] + sv * dh[1], zv]))
    pts = np.array(X + region_pts)
    px = None
    try:
        from ...optics import scene as sc
        from ...physics import medium as md
        from ...render import truth
        scene = sc.tank_scene(config, liquid=md.liquid_from_config(config), extra_points=np.array([cam.center, o]))
        q = np.array([truth.project_refracted(scene, cam, x)[0] for x in pts], float)
        if np.all(np.isfinite(q[:2])):
            px = q
    except Exception:  # noqa: BLE001 - any failure of the refracting model: use the pinhole projection
        px = None
    if px is None:
        px = cam.project(pts)
    v = px[1] - px[0]
    nv = float(np.hypot(*v))
    if not np.all(np.isfinite(px[:2])) or nv <= 0:
        return None
    region = px[2:]
    # image scale along the laser plane's bottom edge (the first n_edge outline points, equally
    # spaced): what a length along the bottom, such as the jump through the bottom glass, spans
    px_per_m = None
    if len(region_pts) >= n_edge:
        steps = np.hypot(*np.diff(region[:n_edge], axis=0).T)
        ds = float(np.hypot(*(region_pts[1][:2] - region_pts[0][:2])))
        if np.all(np.isfinite(steps)) and ds > 0:
            px_per_m = float(np.median(steps)) / ds
    region = region[np.all(np.isfinite(region), axis=1)]
    return {"entry_px": px[0], "entry_dir": v / nv, "region": region if len(region) >= 3 else None,
            "px_per_m": px_per_m, "bottom_jump_px": None if px_per_m is None else px_per_m * _max_bottom_jump(tank, config.get("medium"))}


#: Highest refractive index of a sucrose solution (saturated, ~67 % w/w at 20 C: 1.457), the bound
#: when the config gives no index table of its own.
_N_LIQUID_MAX = 1.46


def _max_liquid_index(medium: dict | None) -> float:
    """The largest index the liquid can have: the largest of the config's ``medium.index_table``
    (another solute, e.g. a brine or glycerol, reaches other indices than sucrose's), else
    :data:`_N_LIQUID_MAX`."""
    if not isinstance(medium, dict) or medium.get("index_table") is None:
        return _N_LIQUID_MAX
    from ...physics import index_table
    return float(np.max(index_table.from_medium(medium).n))


def _max_bottom_jump(tank: dict, medium: dict | None = None) -> float:
    """Longest jump (m) of a beam through the bottom glass: refracted into it, totally reflected at
    its underside, back into the liquid 2 t tan(theta_g) on, theta_g from the normal; at grazing
    incidence sin(theta_g) = n_liquid / n_glass, at most :func:`_max_liquid_index` / n_glass."""
    s = min(_max_liquid_index(medium) / float(tank.get("glass_index", 1.5168)), 0.99)
    return 2.0 * float(tank.get("bottom_thickness", 0.005)) * s / math.sqrt(1.0 - s * s)


def _beam_path(candidates: list[Candidate], live: list[int], cfg: dict, masks, f: int, shape: tuple[int, int],
               source: str, info: dict, guide=None, max_jump_px: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[float, float]]:
    """Link the ``live`` candidates into the beam's one ordered curve (entry first), extended into
    the saturated spots and along its open ends.

    With a ``guide`` (:class:`pipeline.measure.centerline.guide.Guide`) the links follow it
    (:func:`_link_along`); without one they are found from the image alone (:func:`_link`).

    Returns the polyline, its bridged points, a piece number per point (a jump through the
    bottom glass starts a new piece) and the lengths (px) added at the piece ends that were
    extended (:func:`_extend_open_ends`).  Raises
    NoBeamError (with the candidates and masks, for an overlay) when the chain is shorter than
    ``extract.min_length_px``; the other live candidates get the reason "not on the beam path".
    """
    H, W = shape
    chain, links = (_link(candidates, live, cfg, max_jump_px) if guide is None
                    else _link_along(candidates, live, cfg, guide))
    if not chain or sum(candidates[i].length for i in chain) < float(cfg["min_length_px"]):
        for i in live:
            candidates[i].reason = candidates[i].reason or "too short for a beam"
        err = NoBeamError(f"{source}: no laser beam found (no ridge of the selected colour longer than "
                          f"extract.min_length_px = {cfg['min_length_px']} px).")
        err.centerline = Centerline(*(np.zeros(0) for _ in range(15)), candidates=candidates, masks=masks.named,
                                    info=info)
        raise err
    for i in live:
        if i not in chain:
            candidates[i].reason = "not on the beam path"
    poly, bridge, piece, glass = _chain_polyline(candidates, chain, links)
    poly, bridge, piece, glass = _orient(poly, bridge, piece, glass, cfg, W, H)
    if masks.spot_halo.any():
        poly, bridge, piece = _extend_into_spots(poly, bridge, piece, masks.spot_halo > 0, masks.spot_core > 0,
                                                 reach=3.0 * float(cfg["beam_sigma_px"]) + 3.0 * f + 2.0)
    # the ridge detector stops a smoothing scale or so short of where a beam ends, and short of a
    # junction such as the bounce tip, where the beam meets its mirror image in the bottom glass:
    # continue the open ends and both ends of a jump through the bottom glass, so that the fits
    # reach the end, which _beam_end then measures (an occluder's edges are left alone: the beam
    # under it is not measured)
    ends = [(int(piece[0]), False), (int(piece[-1]), True)]
    for k in glass:
        ends += [(k, True), (k + 1, False)]
    poly, bridge, piece, ext = _extend_open_ends(poly, bridge, piece, masks.search > 0,
                                                 reach=6.0 * float(cfg["beam_sigma_px"]) + 2.0 * f, ends=ends)
    return poly, bridge, piece, ext


def _link_along(cands: list[Candidate], live: list[int], cfg: dict, guide) -> tuple[list[int], list[dict]]:
    """Chain the live segments in their order along the predicted beam.

    Each segment's extent along the guide is the arc length of its points' feet on it; a segment
    whose extent lies mostly (over a third of it) within that of a brighter, longer one already
    on the chain is a branch or a ghost beside the beam ("not on the beam path").  Consecutive
    segments that continue each other across at most ``max_gap_px`` are bridged; any other gap
    (an occluder, the bottom glass's jump, a bounce corner) starts a new piece, so no point is
    fitted where the image does not show the beam; a jump between two visible pieces of the
    predicted curve is marked ``glass``.  Same return as :func:`_link`.
    """
    if not live:
        return [], []
    ext = {}
    for i in live:
        _, s, _ = guide.locate(cands[i].points)
        ext[i] = (float(s.min()), float(s.max()), bool(s[-1] >= s[0]))
    chosen: list[int] = []
    for i in sorted(live, key=lambda i: -cands[i].length * max(cands[i].intensity, 1e-12)):
        a, b, _ = ext[i]
        covered = sum(max(0.0, min(b, ext[j][1]) - max(a, ext[j][0])) for j in chosen)
        if covered <= max(b - a, 1e-9) / 3.0:
            chosen.append(i)
    chain = sorted(chosen, key=lambda i: ext[i][0])
    max_gap = float(cfg["max_gap_px"])
    links = []
    for i, j in zip(chain[:-1], chain[1:], strict=True):
        e_from = (i, 1 if ext[i][2] else 0)
        e_to = (j, 0 if ext[j][2] else 1)
        p, t = cands[i].points[-1 if ext[i][2] else 0], _end_dir(cands[i].points, ext[i][2])
        q, tq = cands[j].points[0 if ext[j][2] else -1], _end_dir(cands[j].points, not ext[j][2])
        g = float(np.hypot(*(q - p)))
        cont = g < 2.0 or (g <= max_gap and float(t @ (q - p)) / g > math.cos(math.radians(20))
                           and float(t @ -tq) > math.cos(math.radians(20)))
        # a jump between two visible pieces of the predicted curve is the bottom glass's
        links.append({"ends": (e_from, e_to), "corner": None, "jump": not cont,
                      "glass": not cont and guide.piece_at(ext[i][1]) != guide.piece_at(ext[j][0])})
    return chain, links


def _link(cands: list[Candidate], live: list[int], cfg: dict,
          max_jump_px: float | None = None) -> tuple[list[int], list[dict]]:
    """Greedy chaining of segments into the beam: continuations and bounce corners.

    A jump through the bottom glass may span up to ``max_jump_px`` (the geometry's bound,
    :func:`predict_beam_geometry`'s ``bottom_jump_px`` with a margin), at least 2.5 ``max_gap_px``.

    Returns the chain of candidate indices (from one end) and, for each consecutive pair, the
    link (which ends, corner point or None, whether it jumps through the bottom glass: ``jump``
    and ``glass``).
    """
    if not live:
        return [], []
    max_gap = float(cfg["max_gap_px"])
    ghost_ratio = float(cfg["ghost_max_intensity_ratio"])
    ends = {}
    for i in live:
        p = cands[i].points
        ends[(i, 0)] = (p[0], _end_dir(p, False))
        ends[(i, 1)] = (p[-1], _end_dir(p, True))

    # a bounce through the bottom glass: the beam refracts into the glass, is totally reflected
    # at its underside and re-enters the liquid displaced along the tank by 2 t tan(theta_glass),
    # t the glass thickness (~2 cm for 5 mm glass at grazing incidence: 40-60 px on the shipped
    # scenes); the two legs are mirror images about the bottom, joined by no visible ridge
    max_jump = 2.5 * max_gap if max_jump_px is None else max(2.5 * max_gap, float(max_jump_px))

    def glass_bounce(p, t, q, tq, g):
        u = (q - p) / g
        after = -tq
        b = t + after
        nb = float(np.hypot(*b))
        if nb < 1e-6:
            return None
        b = b / nb
        if (float(t @ u) <= 0.2 or float(after @ u) <= 0.2 or abs(float(u @ b)) < math.cos(math.radians(12))
                or abs(float(t @ b) - float(after @ b)) > 0.08 or float(t @ after) > math.cos(math.radians(10))):
            return None
        return g + 2.0, 0.5 * (p + q)

    def link_cost(e_from, e_to):
        p, t = ends[e_from]
        q, tq = ends[e_to]
        g = float(np.hypot(*(q - p)))
        if g > max_jump:
            return None
        if g > max_gap:
            r = glass_bounce(p, t, q, tq, g)
            return None if r is None else (r[0], r[1], True)
        if g < 2.0:
            return g, None, False
        u = (q - p) / g
        turn = float(t @ (-tq))
        if float(t @ u) > math.cos(math.radians(35)) and turn > math.cos(math.radians(35)):
            return g * (1.0 + 2.0 * (1.0 - turn)), None, False
        # bounce: the two ends' tangent lines meet ahead of both ends
        M = np.column_stack([t, -tq])
        if abs(np.linalg.det(M)) < 0.2:
            return None
        a, b = np.linalg.solve(M, q - p)
        # a piece may reach a few px past the corner (the skeleton runs into the glow at a bounce)
        back = -max(3.0, 0.75 * g)
        if back <= a <= 0.6 * max_gap and back <= b <= 0.6 * max_gap and turn < math.cos(math.radians(30)):
            return 1.5 * (max(a, 0) + max(b, 0)) + 2.0, p + a * t, False
        return glass_bounce(p, t, q, tq, g) and (*glass_bounce(p, t, q, tq, g), True)

    def extend(chain, links, at_front):
        while True:
            cur = chain[0] if at_front else chain[-1]
            # the free end of the current segment
            if len(chain) == 1:
                e_from = (cur, 0) if at_front else (cur, 1)
            else:
                prev_link = links[0] if at_front else links[-1]
                used_end = prev_link["ends"][1] if not at_front else prev_link["ends"][0]
                e_from = (cur, 1 - used_end[1])
            best = None
            for j in live:
                if j in chain:
                    continue
                # the beam is the brightest curve: a Fresnel branch leaving it (a few % at the bottom
                # or a far wall) is never its continuation; half the ghost ratio leaves room for
                # the beam's own attenuation and phase-function changes between pieces
                if cands[j].intensity < 0.5 * ghost_ratio * cands[cur].intensity:
                    continue
                for side in (0, 1):
                    r = link_cost(e_from, (j, side))
                    if r is None:
                        continue
                    # prefer long pieces: a short stray piece near a gap is a dead end more often
                    cost = r[0] - 0.3 * min(cands[j].length, 100.0)
                    if best is None or cost < best[0]:
                        best = (cost, j, side, r[1], r[2])
            if best is None:
                return
            _, j, side, corner, jump = best
            if at_front:
                chain.insert(0, j)
                links.insert(0, {"ends": ((j, side), e_from), "corner": corner, "jump": jump, "glass": jump})
            else:
                chain.append(j)
                links.append({"ends": (e_from, (j, side)), "corner": corner, "jump": jump, "glass": jump})

    # the beam is the brightest long ridge: a ghost can be as long, never as bright
    start = max(live, key=lambda i: cands[i].length * max(cands[i].intensity, 1e-12))
    chain, links = [start], []
    extend(chain, links, at_front=False)
    extend(chain, links, at_front=True)
    return chain, links


def _chain_polyline(cands, chain, links):
    """Concatenate the chained segments (oriented) and the bridges between them.

    Returns the polyline, its bridged points, a piece number per point (a jump is not bridged:
    nothing is visible there; the piece number changes instead) and the pieces ``k`` whose jump
    to piece ``k + 1`` goes through the bottom glass.
    """
    pieces, bridge, piece, glass = [], [], [], []
    pid = 0
    for k, i in enumerate(chain):
        p = cands[i].points
        if k == 0:
            # orientation of the first segment: its linked end goes last
            if links:
                e = links[0]["ends"][0]
                if e[1] == 0:
                    p = p[::-1]
        else:
            e_in = links[k - 1]["ends"][1]
            if e_in[1] == 1:
                p = p[::-1]
            prev_end = pieces[-1][-1]
            corner = links[k - 1]["corner"]
            if links[k - 1].get("jump"):
                if links[k - 1].get("glass"):
                    glass.append(pid)
                pid += 1
            else:
                br = [prev_end] + ([corner] if corner is not None else []) + [p[0]]
                br = np.array(br)
                dense = _densify(br, 0.5)[1:-1]
                if len(dense):
                    pieces.append(dense)
                    bridge.append(np.ones(len(dense), bool))
                    piece.append(np.full(len(dense), pid))
        pieces.append(p)
        bridge.append(np.zeros(len(p), bool))
        piece.append(np.full(len(p), pid))
    return np.vstack(pieces), np.concatenate(bridge), np.concatenate(piece), glass


def _densify(poly: np.ndarray, ds: float) -> np.ndarray:
    s = _arc(poly)
    if s[-1] <= 0:
        return poly[:1]
    t = np.linspace(0, s[-1], max(2, int(math.ceil(s[-1] / ds)) + 1))
    return np.column_stack([np.interp(t, s, poly[:, 0]), np.interp(t, s, poly[:, 1])])


def _orient(poly, bridge, piece, glass, cfg, W, H):
    """Put the end nearer the entry first (the glass jumps' pieces renumbered with the pieces)."""
    if cfg["entry_pixel"] is not None:
        e = np.asarray(cfg["entry_pixel"], float)
        first_is_entry = np.hypot(*(poly[0] - e)) <= np.hypot(*(poly[-1] - e))
    else:
        side = cfg["entry_side"]
        key = {"left": lambda p: p[0], "right": lambda p: W - p[0], "top": lambda p: p[1],
               "bottom": lambda p: H - p[1]}[side]
        first_is_entry = key(poly[0]) <= key(poly[-1])
    if not first_is_entry:
        top = int(piece.max())
        poly, bridge, piece = poly[::-1].copy(), bridge[::-1].copy(), top - piece[::-1]
        glass = sorted(top - 1 - k for k in glass)
    return poly, bridge, piece, glass


def _extend_into_spots(poly: np.ndarray, bridge: np.ndarray, piece: np.ndarray, halo: np.ndarray,
                       core: np.ndarray, reach: float, span: float = 15.0):
    """Continue the chain's open ends straight into the halo of a saturated spot, up to its core.

    Ridge detection keeps out of a spot's halo, so the detected beam stops short of where the
    laser enters through its spot.  An end that reaches the halo within ``reach`` px along its
    outward tangent (over the last ``span`` px) is extended, 0.5 px at a time, while the line
    stays inside the halo and outside the clipped core.  The new points are initial positions only
    (flagged like a bridge): the profile fit decides whether the image holds the beam there.
    """
    H, W = halo.shape

    def walk(p, t):
        out, entered = [], False
        for k in range(1, 10 ** 4):
            q = p + 0.5 * k * t
            ix, iy = int(round(q[0])), int(round(q[1]))
            if not (0 <= ix < W and 0 <= iy < H) or core[iy, ix]:
                break
            if halo[iy, ix]:
                entered = True
            elif entered or 0.5 * k > reach:
                break
            out.append(q)
        return np.array(out) if entered and out else np.zeros((0, 2))

    # the points before the halo (if any) stay: they lie on the extended straight line
    return _walk_ends(poly, bridge, piece, walk, span)[:3]


def _walk_ends(poly: np.ndarray, bridge: np.ndarray, piece: np.ndarray, walk, span: float):
    """Add ``walk(end point, outward tangent)``'s points at both open ends of the chain (flagged
    as bridged, in the end pieces); returns poly, bridge, piece and the two added arrays."""
    first = piece == piece[0]
    last = piece == piece[-1]
    head = walk(poly[0], _end_dir(poly[first], False, span)) if first.sum() >= 2 else np.zeros((0, 2))
    tail = walk(poly[-1], _end_dir(poly[last], True, span)) if last.sum() >= 2 else np.zeros((0, 2))
    poly = np.vstack([head[::-1], poly, tail])
    bridge = np.concatenate([np.ones(len(head), bool), bridge, np.ones(len(tail), bool)])
    piece = np.concatenate([np.full(len(head), piece[0]), piece, np.full(len(tail), piece[-1])])
    return poly, bridge, piece, head, tail


def _extend_open_ends(poly: np.ndarray, bridge: np.ndarray, piece: np.ndarray, blocked: np.ndarray,
                      reach: float, ends: list[tuple[int, bool]] | None = None, span: float = 15.0):
    """Continue piece ends straight along their outward tangents by ``reach`` px.

    ``ends`` lists ``(piece, at_end)``: the piece's last point (``at_end``) or its first; by
    default the chain's two open ends.  The walk (0.5 px steps) stops at the image border and in
    ``blocked`` pixels (masks, a saturated spot's halo: an end already run into a spot is not
    extended again).  The new points are initial positions only (flagged like a bridge);
    :func:`_beam_end` measures where the beam really ends and the points beyond are dropped.

    Returns the new polyline, bridge and piece arrays and, per end in ``ends``, ``(piece,
    at_end, length added in px)``.
    """
    H, W = blocked.shape
    if ends is None:
        ends = [(int(piece[0]), False), (int(piece[-1]), True)]

    def walk(p, t):
        out = []
        for k in range(1, int(2.0 * reach) + 1):
            q = p + 0.5 * k * t
            ix, iy = int(round(q[0])), int(round(q[1]))
            if not (0 <= ix < W and 0 <= iy < H) or blocked[iy, ix]:
                break
            out.append(q)
        return np.array(out).reshape(-1, 2)

    want = set(ends)
    P, B, K, ext = [], [], [], {}
    for k in np.unique(piece):
        m = piece == k
        pp, bb = poly[m], bridge[m]
        head = walk(pp[0], _end_dir(pp, False, span)) if (k, False) in want and len(pp) >= 2 else np.zeros((0, 2))
        tail = walk(pp[-1], _end_dir(pp, True, span)) if (k, True) in want and len(pp) >= 2 else np.zeros((0, 2))
        P += [head[::-1], pp, tail]
        B += [np.ones(len(head), bool), bb, np.ones(len(tail), bool)]
        K.append(np.full(len(head) + len(pp) + len(tail), k))
        ext[(int(k), False)], ext[(int(k), True)] = 0.5 * len(head), 0.5 * len(tail)
    return np.vstack(P), np.concatenate(B), np.concatenate(K), [(k, e, ext[(k, e)]) for k, e in ends]


def _resample_chain(poly, bridge, piece, step):
    """Resample each piece at ``step`` px of arc length (a glass jump is not resampled)."""
    out, brs, ids = [], [], []
    for k in np.unique(piece):
        m = piece == k
        pp = poly[m]
        s = _arc(pp)
        t = np.arange(0.0, s[-1] + 1e-9, step)
        out.append(np.column_stack([np.interp(t, s, pp[:, 0]), np.interp(t, s, pp[:, 1])]))
        brs.append(np.interp(t, s, bridge[m].astype(float)) > 0.5)
        ids.append(np.full(len(t), k))
    return np.vstack(out), np.concatenate(brs), np.concatenate(ids)

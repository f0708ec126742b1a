"""Where the guide says the image cannot localise the beam (issue 16, the split scene's turns).

A guide's fan of sub-rays (pipeline.measure.centerline.fan) predicts the beam's streak and every
other streak of the beam beside it; :meth:`Guide.unresolved` flags the extraction's points where
another streak stands out inside the fit's window (or lies nearer the point than the beam's own
ridge), past the end of a streak the ridge jumps from, or on a stretch that is not clear.  These
tests build the fan's curves by hand: two streaks crossing, a ridge that jumps, one smooth streak.
"""

import numpy as np

from pipeline.measure import centerline as C
from pipeline.measure.centerline.fan import Bundle, bundle_centre, jump_ends
from pipeline.measure.centerline.guide import Guide


def _streak(x, y0, slope, n, spread, rng):
    """``n`` sub-rays' image curves about the line y = y0 + slope x, offsets within +-spread px."""
    return [np.column_stack([x, y0 + slope * x + dv]) for dv in rng.uniform(-spread, spread, n)]


def _guide(b: Bundle) -> Guide:
    return Guide(curve=b.ridge[b.clear], sd=np.zeros(int(b.clear.sum())), source="test", image=b)


def _on(b: Bundle, x):
    """Points on the bundle's ridge at the positions ``x`` along it."""
    return np.column_stack([x, np.interp(x, b.ridge[:, 0], b.ridge[:, 1])])


def test_a_streak_crossing_the_beam_is_flagged_where_it_stands_out_in_the_fit_window():
    rng = np.random.default_rng(2)
    x = np.arange(0.0, 200.0, 0.5)
    beam = _streak(x, 100.0, 0.2, 24, 0.5, rng)
    other = _streak(x, 140.0, -0.2, 20, 0.5, rng)  # crosses the beam at x = 100, 40 px off at the ends
    w = np.full(44, 1.0 / 44)
    b = bundle_centre(beam + other, w, np.column_stack([x, 100.0 + 0.2 * x]), sigma_px=1.0)
    # the beam is the part nearest the central ray: its ridge stays on it through the crossing
    assert np.allclose(b.ridge[:, 1], 100.0 + 0.2 * b.ridge[:, 0], atol=0.6)
    # the other streak is seen as one beside it, as far along the beam's normal as the two lines
    # are apart there (0.4 px per px along x, vertically), until the two profiles merge near the
    # crossing
    sep = 0.4 * np.abs(b.ridge[:, 0] - 100.0) * np.sqrt(1.0 + 0.2 ** 2) / (1.0 - 0.2 * 0.2)
    seen = (sep > 3.5) & (sep < 15.0)
    assert np.allclose(b.crowd[seen], sep[seen], atol=0.5)
    assert np.all(np.isinf(b.crowd[sep > 25.0]))  # beyond crowd_px (20 px): nothing beside it
    g = _guide(b)
    half_window = np.full(3, 4.0)
    # on the beam: 8 px from the crossing the other streak's peak is 3.4 px off, inside the
    # window; 30 px from it 12.7 px off, outside; on the other streak 20 px from the crossing
    # (8.5 px off the beam, outside the window, but nearer it than the beam's ridge)
    pts = np.vstack([_on(b, np.array([92.0, 130.0])), [[80.0, 140.0 - 0.2 * 80.0]]])
    assert g.unresolved(pts, half_window).tolist() == [True, False, True]
    # a wider window (a wider beam) takes the streak 30 px from the crossing in too
    assert g.unresolved(_on(b, np.array([130.0])), np.array([14.0])).tolist() == [True]


def test_a_smooth_beam_is_never_unresolved():
    # one streak (a smooth profile, the real scene and the lab series): nothing beside it, no
    # jump, every row clear, so the guide flags no point, however wide the window
    rng = np.random.default_rng(3)
    x = np.arange(0.0, 200.0, 0.5)
    b = bundle_centre(_streak(x, 50.0, 0.3, 32, 1.0, rng), np.full(32, 1 / 32), np.column_stack([x, 50 + 0.3 * x]),
                      sigma_px=1.5)
    assert b.clear.all() and np.isinf(b.crowd).all() and not b.end.any()
    pts = _on(b, np.linspace(1.0, 199.0, 50)) + [0.0, 1.5]
    assert not _guide(b).unresolved(pts, np.full(50, 30.0)).any()


def test_a_centre_past_the_end_of_a_streak_the_ridge_jumps_from_is_unresolved():
    # the split scene's second bounce: the dive's streak goes into the bottom glass and the ridge
    # jumps 14 px to a later-diving streak; the extraction ran on past the dive's end
    x = np.arange(0.0, 100.0, 0.5)
    ridge = np.column_stack([x, np.where(x <= 50.0, 0.2 * x, 24.0 + 0.2 * (x - 50.0))])
    adjacent = np.ones(len(x) - 1, bool)
    end = jump_ends(ridge, adjacent)
    k = int(np.flatnonzero(x == 50.0)[0])
    assert np.allclose(end[k], np.array([1.0, 0.2]) / np.hypot(1.0, 0.2))
    assert np.allclose(end[k + 1], -np.array([1.0, 0.2]) / np.hypot(1.0, 0.2))
    assert np.count_nonzero(np.any(end != 0, axis=1)) == 2
    n = len(x)
    b = Bundle(ridge, np.ones(n), np.ones(n, bool), np.full(n, np.inf), end)
    pts = np.array([[52.0, 10.6], [47.0, 9.5], [80.0, 30.0]])  # past the end, before it, on the next streak
    assert _guide(b).unresolved(pts, np.full(3, 4.0)).tolist() == [True, False, False]
    # a step across a stretch the camera does not see (the bottom glass) is no jump between streaks
    no_jump = adjacent.copy()
    no_jump[k] = False
    assert not jump_ends(ridge, no_jump).any()
    # nor a step to the last few rows before the view ends (the lab series' far end)
    short = ridge[x <= 55.0]
    assert not jump_ends(short, np.ones(len(short) - 1, bool)).any()


def test_a_point_nearest_a_row_that_is_not_clear_is_unresolved():
    x = np.arange(0.0, 60.0, 0.5)
    ridge = np.column_stack([x, np.zeros(len(x))])
    clear = x >= 30.0  # e.g. the bent part within two FWHM of the part that went on
    b = Bundle(ridge, np.ones(len(x)), clear, np.full(len(x), np.inf), np.zeros((len(x), 2)))
    assert _guide(b).unresolved(np.array([[10.0, 0.4], [40.0, 0.4]]), np.full(2, 4.0)).tolist() == [True, False]
    # a guide without the fan's prediction (a central ray's curve) flags nothing
    assert not Guide(curve=ridge, sd=np.zeros(len(x)), source="test").unresolved(ridge[:5], np.ones(5)).any()


def test_unresolved_points_are_no_measurement_anywhere():
    from pipeline.infer.fit import FLAG_INVALID as FIT_INVALID
    assert C.FLAG_UNRESOLVED & C.FLAG_INVALID and C.FLAG_UNRESOLVED & FIT_INVALID
    assert FIT_INVALID == C.FLAG_INVALID | C.FLAG_PREDICTED  # one definition: the fit skips the same rows
    assert C.FLAG_NAMES[C.FLAG_UNRESOLVED] == "streaks_unresolved"


def test_overlay_tags_the_unresolved_stretch():
    n = 60
    x = np.linspace(10.0, 110.0, n)
    y = np.full(n, 40.0)
    flags = np.zeros(n, np.int64)
    flags[20:35] = C.FLAG_UNRESOLVED
    z = np.zeros(n)
    cl = C.Centerline(s=x - 10, x=x, y=y, x_undist=x, y_undist=y, sigma_perp=z + 0.1, sigma_x=z, sigma_y=z,
                      sigma_x_undist=z, sigma_y_undist=z, nx=z, ny=z + 1, width=z + 1, intensity=z + 1, flags=flags)
    ov = C.draw_overlay(np.zeros((80, 120, 3), np.float32), cl)
    orange = np.all(ov == (0, 165, 255), axis=2)
    assert orange[38:43, 50:70].any() and not orange[38:43, 12:40].any()


def _dive(spread_slope, n=24, glass=50.0, rng=None, spread_y=1.5):
    """``n`` sub-rays diving from y = 10 +- ``spread_y`` at slopes 0.4 +- ``spread_slope`` into the bottom glass at
    y = ``glass`` and rising again 50 px further on (unseen in between: through the glass): each
    curve's dive, then a gap, then its rise."""
    rng = rng or np.random.default_rng(5)
    out = []
    for y0, s in zip(rng.uniform(-spread_y, spread_y, n) + 10.0, 0.4 + rng.uniform(-spread_slope, spread_slope, n), strict=True):
        hit = (glass - y0) / s
        x1 = np.arange(0.0, hit, 0.5)
        x2 = np.arange(hit + 50.0, hit + 110.0, 0.5)
        out.append(np.vstack([np.column_stack([x1, y0 + s * x1]), np.column_stack([x2, glass - s * (x2 - hit - 50.0)])]))
    return out


def _tips(curves, sigma=1.5):
    from pipeline.measure.centerline.fan import leaving_share, tip_rows
    mid = curves[len(curves) // 2]
    b = bundle_centre(curves, np.full(len(curves), 1.0 / len(curves)), mid, sigma_px=sigma)
    ridge = b.ridge[np.isfinite(b.ridge[:, 0])]
    axis = (mid[-1] - mid[0]) / np.hypot(*(mid[-1] - mid[0]))
    half = b.half[np.isfinite(b.ridge[:, 0])]
    return ridge, tip_rows(ridge, leaving_share(curves, np.full(len(curves), 1.0 / len(curves)), ridge, axis, sigma),
                           half, sigma)


def test_the_tip_where_the_beams_streak_goes_into_the_glass_is_unresolved():
    # the split scene's bounce tips: the bent part is spread (its sub-rays reach the glass over
    # ~10 px), its streak's sub-rays go into the glass one after another and the ridge slides onto
    # those that dive later; the glass cuts the profile across the beam. From where half the
    # ridge's own sub-rays' power leaves the view to the end of the dive, the rows are a tip
    curves = _dive(0.03)
    ridge, tip = _tips(curves)
    hits = np.array([c[np.flatnonzero(np.hypot(*np.diff(c, axis=0).T) > 5.0)[0], 0] for c in curves])
    dive = ridge[:, 0] < hits.max() + 1.0
    assert tip.any() and not tip[~dive].any()  # at the dive's end, none on the rise
    t = np.flatnonzero(tip)
    assert np.all(np.diff(t) == 1) and t[-1] == np.flatnonzero(dive)[-1]  # one run, to the dive's end
    # it starts after the first sub-rays went in and before the last (within the spread of the hits)
    assert hits.min() - 2.0 < ridge[t[0], 0] < hits.max()
    n = len(ridge)
    b = Bundle(ridge, np.ones(n), np.ones(n, bool), np.full(n, np.inf), np.zeros((n, 2)), tip)
    pts = ridge[[t[0] + 2, t[0] - 20]] + [0.0, 0.5]  # on the tip, and 10 px before it
    assert _guide(b).unresolved(pts, np.full(2, 4.0)).tolist() == [True, False]
    # without the tip rows (the fan's prediction before this rule) the same point was valid
    assert not _guide(b._replace(tip=None)).unresolved(pts[:1], np.full(1, 4.0)).any()


def test_sub_rays_whose_curves_end_leave_no_tip():
    # a curve that ends (the image's border, the end wall) is not a streak going into the glass
    curves = [c[:np.flatnonzero(np.hypot(*np.diff(c, axis=0).T) > 5.0)[0] + 1] for c in _dive(0.03)]
    assert not _tips(curves)[1].any()


def test_a_narrow_beams_end_in_the_glass_is_no_tip():
    # a smooth profile's beam (the real scene, the lab series): its sub-rays lie within a streak sd
    # of the ridge, go into the glass within a few px and the beam ends in a step the extraction
    # measures; its profile across is whole up to there. Its own sub-rays leave the view as the
    # spread beam's do, but nothing is flagged
    from pipeline.measure.centerline.fan import leaving_share
    curves = _dive(0.0, spread_y=0.5)
    ridge, tip = _tips(curves)
    mid = curves[len(curves) // 2]
    axis = (mid[-1] - mid[0]) / np.hypot(*(mid[-1] - mid[0]))
    assert leaving_share(curves, np.full(len(curves), 1.0 / len(curves)), ridge, axis, 1.5).max() >= 0.5
    assert not tip.any()

"""``rrte bench extract``: accuracy and speed on synthetic beams and on rrte's own renders, against their truth."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ...errors import NoBeamError
from .extract import extract
from .offsets import signed_offsets
from .output import extract_file
from .result import Centerline
from .ridges import _arc
from .settings import EXTRACT_DEFAULTS, extract_config

#: The cluttered test scene of issue 16 (tests/data/real_scene/make_real_scene.py).
REAL_SCENE = Path(__file__).resolve().parents[3] / "tests" / "data" / "real_scene"
#: the sharp profile that splits the beam (issue 16; tests/data/split_scene/make_split_scene.py)
SPLIT_SCENE = REAL_SCENE.parent / "split_scene"
#: configs/bending.yaml's widening, skewing beam, rendered continuous (tests/data/bending_scene/make_bending_scene.py)
BENDING_SCENE = REAL_SCENE.parent / "bending_scene"


# =================================================================================================
# benchmark
# =================================================================================================
def bench_extract(seed: int = 7, include_24mp: bool = True, include_split: bool = True,
                  render_case: dict[str, Any] | None = None) -> dict[str, Any]:
    """Measure accuracy and speed on synthetic images generated here (see pipeline.workflow.synthetic_beam).

    Parameters
    ----------
    seed : int
        Seed of the synthetic photo's noise.
    include_24mp : bool
        Also time the extraction of a 24-megapixel photo.
    include_split : bool
        Also extract the beam-splitting scene (tests/data/split_scene), unguided and guided.
    render_case : dict, optional
        What :func:`bench_render_case` returned for configs/bouncing_330.yaml at its default
        size, if the caller has made it already (the render is most of this bench's time; the
        test suite shares one with its own render tests); by default it is rendered here.

    Returns
    -------
    dict
        ``rms_px_clean``, ``rms_px_photo`` (RMS perpendicular distance to the true centerline over
        valid points), ``completeness`` (photo: fraction of the true visible length recovered as
        measurements, :func:`pipeline.workflow.synthetic_beam.visible_truth`), ``completeness_whole_length``
        (the same over the whole true length),
        ``completeness_clean``, ``max_false_segment_px`` (photo), ``normalised_residual_std``
        (photo); ``rms_px_render_clean``, ``rms_px_render_photo``, ``completeness_render`` (photo),
        ``completeness_render_clean``, ``max_false_segment_px_render``,
        ``normalised_residual_std_render`` on a reduced render of configs/bouncing_330.yaml
        (:func:`bench_render_case`; absent when the repository's configs are not at hand);
        ``completeness_real_scene``, ``points_over_1px_real_scene``, ``rms_px_real_scene`` on the
        cluttered test photo of tests/data/real_scene (:func:`real_scene_case`; absent without it),
        the same with the suffix ``_x2`` on the scene at twice the resolution and ``_x2_prior_guide``
        there with ``--guide prior``; ``completeness_split_scene``, ``points_over_3px_split_scene``,
        ``median_px_split_scene``, ``max_px_split_scene``, ``rms_px_split_scene`` on the beam a sharp layer splits
        (tests/data/split_scene, :func:`split_scene_case`; absent without it or with
        ``include_split=False``: six more extractions), the same with the
        suffix ``_prior_guide`` and ``_truth_guide`` (a fit guide at the scene's own parameters),
        and ``_truth_guide_luma`` (that guide, ``extract.localise: luma``);
        ``rms_px_split_scene_photo_model`` and ``max_leg_mean_px_split_scene_photo_model`` (the
        truth-guided extraction minus the fit's photo model's centres at the truth, 2048 sub-rays:
        :func:`split_scene_photo_model_case`), the same with ``_512`` (the fit's default sub-rays);
        ``rms_px_bending_scene_clean``, ``completeness_bending_scene_clean``,
        ``max_false_segment_px_bending_scene_clean`` and the same ``_photo`` on the widening beam of
        tests/data/bending_scene (:func:`bending_scene_case`);
        ``seconds_1600x1000`` and ``seconds_24mp`` (wall time of :func:`extract` on the
        decoded photo, this machine), and ``threads``.
    """
    from numba import get_num_threads

    from ... import config as config_mod
    from ...workflow import synthetic_beam as sb
    out: dict[str, Any] = {}
    cfg = extract_config({})
    scene = sb.BeamScene()
    clean, truth = sb.render_clean(scene)
    meta = {"encoding": "linear", "saturation": float("inf")}
    cl = extract(clean, meta, cfg)
    r = sb.compare_to_truth(cl.xy(), truth)
    out["rms_px_clean"] = r["rms_px"]
    out["completeness_clean"] = r["completeness"]
    ps = sb.photo_scene()
    jpg, truth = sb.photo_jpeg(ps, seed=seed)
    img = _decode_jpeg_bytes(jpg)
    meta = {"encoding": "srgb", "saturation": 1.0}
    t0 = time.perf_counter()
    cl = extract(img, meta, cfg)
    out["seconds_1600x1000"] = time.perf_counter() - t0
    # completeness over the visible length: the entry spot's clipped core hides the beam's first
    # ~6 px (pipeline.workflow.synthetic_beam.visible_truth)
    r = sb.compare_to_truth(cl.xy(), truth, visible=sb.visible_truth(ps))
    out["rms_px_photo"] = r["rms_px"]
    out["completeness"] = r["completeness"]
    # the same over the whole true length, the hidden core included (the stricter figure)
    out["completeness_whole_length"] = sb.compare_to_truth(cl.xy(), truth)["completeness"]
    out["max_false_segment_px"] = r["max_false_segment_px"]
    sgn = _signed_residuals(cl, truth)
    out["normalised_residual_std"] = float(np.std(sgn))
    if include_24mp:
        big = sb.photo_scene(scale=6000 / 1600).scaled(1.0, sigma=5.0)
        jpg, truth = sb.photo_jpeg(big, seed=seed + 1)
        img = _decode_jpeg_bytes(jpg)
        # the same tank photographed at 3.75x the resolution: pixel lengths of the config scale too
        z = 6000 / 1600
        cfg24 = extract_config({"beam_sigma_px": 5.0, **{k: EXTRACT_DEFAULTS[k] * z for k in (
            "ghost_max_distance_px", "max_gap_px", "min_length_px", "min_curvature_radius_px",
            "background_scale_px")}})
        t0 = time.perf_counter()
        cl = extract(img, meta, cfg24)
        out["seconds_24mp"] = time.perf_counter() - t0
        r = sb.compare_to_truth(cl.xy(), truth, visible=sb.visible_truth(big))
        out["rms_px_24mp"] = r["rms_px"]
        out["completeness_24mp"] = r["completeness"]
    # a physically based render of the shipped bouncing-beam scene (reduced size), if the repository's
    # configs are at hand
    cfg_path = config_mod.DEFAULT_CONFIG
    rr = render_case
    if rr is None and cfg_path.is_file():
        import tempfile
        with tempfile.TemporaryDirectory() as td:
            rr = bench_render_case(cfg_path, td)
    if rr is not None:
        out["rms_px_render_clean"] = rr["clean"]["rms_px"]
        out["rms_px_render_photo"] = rr["photo"]["rms_px"]
        out["completeness_render"] = rr["photo"]["completeness"]
        out["completeness_render_clean"] = rr["clean"]["completeness"]
        out["max_false_segment_px_render"] = max(rr["clean"]["max_false_segment_px"], rr["photo"]["max_false_segment_px"])
        out["normalised_residual_std_render"] = rr["photo"]["normalised_residual_std"]
    # the cluttered test photo of issue 16 (bars: completeness >= 0.95, no point over 1 px, RMS <= 0.1 px)
    # and at twice the resolution (the bottom glass's jump ~100 px), from the image alone and with
    # the prior's predicted envelope as guide
    if (REAL_SCENE / "photo.jpg").is_file():
        import tempfile
        for key, scale, guide in (("real_scene", 1, None), ("real_scene_x2", 2, None),
                                  ("real_scene_x2_prior_guide", 2, "prior")):
            with tempfile.TemporaryDirectory() as td:
                rs = real_scene_case(td, scale=scale, guide=guide)
            out["completeness_" + key] = rs["completeness"]
            out["points_over_1px_" + key] = rs["points_over_1px"]
            out["rms_px_" + key] = rs["rms_px"]
    # the widening, skewing beam of configs/bending.yaml, rendered continuous (1024 sub-rays),
    # against the beam image's centre (the forward model's central ray plus its image offset)
    if (BENDING_SCENE / "photo.jpg").is_file():
        import tempfile
        with tempfile.TemporaryDirectory() as td:
            bs = bending_scene_case(td)
        for kind in ("clean", "photo"):
            for fig in ("rms_px", "completeness", "max_false_segment_px"):
                out[f"{fig}_bending_scene_{kind}"] = bs[kind][fig]
    # the beam split by a sharp layer: how much of its bent part's image is followed, from the
    # image alone, with the prior's and the truth's guide (docs/extraction.md says how far it falls short)
    if include_split and (SPLIT_SCENE / "photo.jpg").is_file():
        import tempfile
        with tempfile.TemporaryDirectory() as td:
            cases = {}
            for key, guide, ext in (("split_scene", None, None), ("split_scene_prior_guide", "prior", None),
                                    ("split_scene_truth_guide", "truth", None),
                                    ("split_scene_truth_guide_luma", "truth", {"localise": "luma"})):
                (Path(td) / key).mkdir()
                cases[key] = (Path(td) / key, split_scene_case(Path(td) / key, guide=guide, extract=ext))
                for fig in ("completeness", "points_over_3px", "median_px", "max_px", "rms_px"):
                    v = cases[key][1][fig]  # no point within 1 px of the beam: no RMS (null, not NaN, in the JSON)
                    out[f"{fig}_{key}"] = None if isinstance(v, float) and not np.isfinite(v) else v
            # what the fit compares: the truth-guided extraction against its photo model's prediction
            # at the truth, with 2048 sub-rays and with the fit's default 512 (the 512-sub-ray beam is
            # not continuous on this split beam's second bounce)
            wd, rs = cases["split_scene_truth_guide"]
            for sfx, n_sub in (("", 2048), ("_512", 512)):
                pm = split_scene_photo_model_case(wd, sub_rays=n_sub, case=rs)
                out[f"rms_px_split_scene_photo_model{sfx}"] = pm["rms_px"]
                out[f"max_leg_mean_px_split_scene_photo_model{sfx}"] = float(np.nanmax(np.abs(pm["leg_means_px"])))
    out["threads"] = int(get_num_threads())
    return out


def render_truth(exr_path: str | os.PathLike, config: dict) -> dict[str, Any]:
    """Ground truth of a render for :func:`compare_to_render_truth`.

    Returns
    -------
    dict
        ``pieces``: the visible true main-branch centerline (``truth.beam_px`` of the EXR header)
        split where it leaves the liquid (bottom glass, image border); ``others``: the projected
        centerlines of the render's other Fresnel branches (traced here from the central laser
        ray with the config's tracer settings, projected as :func:`pipeline.render.truth.ground_truth`
        projects the main one).
    """
    from ...imageio import header_json, read_exr
    from ...optics import camera as cm
    from ...optics import scene as sc
    from ...optics import tracer as tr
    from ...physics import medium as md
    from ...render import truth as tru
    _, attrs = read_exr(exr_path)
    t = header_json(attrs, "truth")
    px = np.asarray(t["beam_px"], float).reshape(-1, 2)
    vis = np.asarray(t["visible"], bool)
    pieces = _split_visible(px, vis)
    cam = cm.camera_from_config(config["camera"])
    scene = sc.tank_scene(config, liquid=md.liquid_from_config(config), extra_points=np.array([cam.center]))
    paths = tr.trace_branches(scene, np.asarray(config["laser"]["position"], float),
                              np.asarray(config["laser"]["direction"], float), tr.settings_from_config(config))
    others = []
    for path in paths[1:]:
        g = tru.ground_truth(config, scene, cam, main=path)
        others += _split_visible(np.asarray(g["beam_px"], float).reshape(-1, 2), np.asarray(g["visible"], bool))
    return {"pieces": pieces, "others": others}


def _split_visible(px: np.ndarray, vis: np.ndarray, jump: float = 3.0) -> list[np.ndarray]:
    out = []
    ok = vis & np.all(np.isfinite(px), axis=1)
    idx = np.nonzero(ok)[0]
    if len(idx) < 2:
        return out
    # truth points are ~1 px apart: a longer step is a crossing of the glass or the image border
    brk = np.nonzero((np.diff(idx) > 1) | (np.hypot(*np.diff(px[idx], axis=0).T) > jump))[0]
    for run in np.split(idx, brk + 1):
        if len(run) >= 2:
            out.append(px[run])
    return out


def compare_to_render_truth(cl: Centerline, truth: dict, overlap_px: float, match_px: float = 1.0) -> dict[str, Any]:
    """Figures of merit of an extracted centerline against a render's truth (:func:`render_truth`).

    ``rms_px``: RMS perpendicular distance of the valid points within ``match_px`` of a true
    piece; ``completeness``: fraction of the true visible length (``truth['visible']`` when given:
    the pieces less what an occluder hides; else ``truth['pieces']``), less the stretches within
    ``overlap_px`` of another branch, that has a valid point within ``match_px``;
    ``max_false_segment_px``: longest run of valid points farther than ``match_px`` from the truth
    (arc length, runs broken by gaps over 2 px); ``normalised_residual_std``: sd of the signed
    residuals over ``sigma_perp``; ``mean_signed_offset_px``: their mean (a bias of the centre
    along the normals, :mod:`.offsets`); ``outside_image``: points outside the image.
    """
    from scipy.spatial import cKDTree

    from ...workflow import synthetic_beam as sb
    pieces = truth["pieces"]
    m = cl.valid
    xy = np.column_stack([cl.x[m], cl.y[m]])
    nrm = np.column_stack([cl.nx[m], cl.ny[m]])
    res, d = signed_offsets(xy, nrm, pieces)
    ok = d <= match_px
    run, worst = 0.0, 0.0
    for i in range(len(xy)):
        if ok[i]:
            run = 0.0
            continue
        step = float(np.hypot(*(xy[i] - xy[i - 1]))) if i > 0 else 0.0
        run = run + step if i > 0 and not ok[i - 1] and step <= 2.0 else 1.0
        worst = max(worst, run)
    tree = cKDTree(xy) if len(xy) else None
    others = [o for o in truth["others"] if len(o) >= 2]
    total = covered = 0.0
    for pc in truth.get("visible", pieces):
        mid = 0.5 * (pc[1:] + pc[:-1])
        seg = np.hypot(*np.diff(pc, axis=0).T)
        free = np.ones(len(mid), bool)
        for o in others:
            free &= sb.distance_to_polyline(mid, o)[0] > overlap_px
        hit = tree.query(mid)[0] <= match_px if tree is not None else np.zeros(len(mid), bool)
        total += float(seg[free].sum())
        covered += float(seg[free & hit].sum())
    z = res[ok] / cl.sigma_perp[m][ok]
    return {"rms_px": float(np.sqrt(np.mean(d[ok] ** 2))) if ok.any() else float("nan"),
            "completeness": covered / total if total > 0 else 0.0, "max_false_segment_px": worst,
            "normalised_residual_std": float(np.std(z)) if len(z) > 2 else float("nan"),
            "true_length_px": total, "n_valid": int(m.sum()), "n_false": int((~ok).sum()),
            "mean_signed_offset_px": float(np.mean(res[ok])) if ok.any() else float("nan")}


def bench_render_case(config_path: str | os.PathLike, workdir: str | os.PathLike, width: int = 800,
                      height: int = 500, fx: float = 1500.0, sub_rays: int = 48) -> dict[str, Any]:
    """Render a smaller version of a scene config with ``rrte simulate`` and extract from it.

    Returns a dict with the figures of :func:`compare_to_render_truth` for the clean EXR
    (``clean``) and the photo-like JPEG (``photo``), and the paths used.
    """
    import yaml

    from ... import cli
    from ... import config as config_mod
    workdir = Path(workdir)
    raw = yaml.safe_load(Path(config_path).read_text())
    raw.setdefault("camera", {}).update({"width": int(width), "height": int(height), "fx": float(fx)})
    raw.setdefault("render", {})["sub_rays"] = int(sub_rays)
    cfg_path = workdir / "render_case.yaml"
    cfg_path.write_text(yaml.safe_dump(raw))
    exr, jpg = workdir / "render_case.exr", workdir / "render_case.jpg"
    import contextlib
    import sys
    with contextlib.redirect_stdout(sys.stderr):  # keep a JSON-printing caller's stdout clean
        rc = cli.main(["simulate", str(cfg_path), "-o", str(exr), "--photo", str(jpg), "--quiet"])
    if rc:
        raise RuntimeError(f"rrte simulate {cfg_path} exited {rc}")
    cfg = config_mod.load(cfg_path)
    truth = render_truth(exr, cfg)
    overlap = 2.0 * 2.3548 * float(extract_config(cfg.get("extract"))["beam_sigma_px"])  # two FWHM
    out: dict[str, Any] = {"config": str(cfg_path), "exr": str(exr), "jpg": str(jpg), "truth": truth,
                           "overlap_px": overlap}
    return {**out, **_clean_and_photo(cfg, cfg_path, exr, jpg, truth, overlap, workdir)}


def _clean_and_photo(cfg: dict, cfg_path: Path, exr: Path, jpg: Path, truth: dict, overlap: float,
                     workdir: Path) -> dict[str, Any]:
    """Extract a render's clean EXR and its photo with the config's defaults and compare each with
    the truth: ``clean`` and ``photo`` (figures, ``seconds``, ``outside_image``) and their centerlines."""
    W, H = cfg["camera"]["width"], cfg["camera"]["height"]
    out: dict[str, Any] = {}
    for name, img_path in (("clean", exr), ("photo", jpg)):
        t0 = time.perf_counter()
        cl = extract_file(img_path, cfg, workdir / f"{name}.csv", overlay=workdir / f"{name}.png",
                          config_source=str(cfg_path))
        r = compare_to_render_truth(cl, truth, overlap)
        r["seconds"] = time.perf_counter() - t0
        r["outside_image"] = int(np.sum((cl.x < -0.5) | (cl.x > W - 0.5) | (cl.y < -0.5) | (cl.y > H - 0.5)))
        out[name] = r
        out[name + "_centerline"] = cl
    return out


def _decode_jpeg_bytes(buf: bytes) -> np.ndarray:
    from ...imageio import _SRGB_LUT8
    a = cv2.imdecode(np.frombuffer(buf, np.uint8), cv2.IMREAD_COLOR)
    return _SRGB_LUT8[a[:, :, ::-1]]


def _signed_residuals(cl: Centerline, truth: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """(extracted - truth) . normal / sigma_perp over the valid points (or the rows in ``mask``)."""
    from ...workflow import synthetic_beam as sb
    m = cl.valid if mask is None else mask
    xy = np.column_stack([cl.x[m], cl.y[m]])
    d, s = sb.distance_to_polyline(xy, truth)
    st = _arc(truth)
    fx = np.interp(s, st, truth[:, 0])
    fy = np.interp(s, st, truth[:, 1])
    res = (xy[:, 0] - fx) * cl.nx[m] + (xy[:, 1] - fy) * cl.ny[m]
    return res / cl.sigma_perp[m]



def real_scene_case(workdir: str | os.PathLike, scene_dir: str | os.PathLike = REAL_SCENE,
                    guide: str | os.PathLike | None = None, scale: int = 1,
                    extract: dict | None = None) -> dict[str, Any]:
    """Extract a committed cluttered test photo (rotated camera, background, markers, the bottom
    glass's jump and its faint direct reflection, a ruler across the beam, a reflection band, a
    label) with ``extract_file`` and the scene's config, and compare with its truth.

    ``scale`` 1 is the 800 x 500 px photo, 2 the same scene rendered at 1600 x 1000 px (files
    ``*_x2.*``); ``guide`` is passed to ``extract_file`` (a fit JSON or "prior"); ``extract``
    overrides keys of the scene config's ``extract`` section.

    Returns the figures of :func:`compare_to_render_truth` (completeness over the visible beam:
    the truth less the stretches an opaque occluder hides), ``points_over_1px`` (valid points
    farther than 1 px from the true beam), the centerline and the paths used.
    """
    import json

    from ... import config as config_mod
    scene_dir = Path(scene_dir)
    sfx = "" if scale == 1 else f"_x{scale}"
    cfg_path = scene_dir / f"scene{sfx}.yaml"
    cfg = config_mod.load(cfg_path)
    if extract:
        cfg["extract"] = {**(cfg.get("extract") or {}), **extract}
    raw = json.loads((scene_dir / f"truth{sfx}.json").read_text())
    truth = {k: [np.asarray(p, float) for p in raw[k]] for k in ("pieces", "visible", "others")}
    overlap = 2.0 * 2.3548 * 2.0 * scale  # two FWHM of the beam (sigma 2 px at scale 1)
    workdir = Path(workdir)
    cl = extract_file(scene_dir / f"photo{sfx}.jpg", cfg, workdir / f"real_scene{sfx}.csv",
                      overlay=workdir / f"real_scene{sfx}.png", config_source=str(cfg_path), guide=guide)
    r = compare_to_render_truth(cl, truth, overlap)
    r["points_over_1px"] = r["n_false"]
    return {**r, "centerline": cl, "truth": truth, "occluders": raw["occluders"], "config": cfg}


def split_scene_case(workdir: str | os.PathLike, guide: str | os.PathLike | None = None,
                     extract: dict | None = None) -> dict[str, Any]:
    """Extract the split-beam test photo (tests/data/split_scene) and compare it with the beam's
    image (its truth's ``pieces``: the ridge of the render's sub-rays that bend with the central
    ray, :mod:`.fan`; completeness over ``visible``, the stretches clear of the straight part):
    :func:`real_scene_case`'s figures plus ``points_over_3px``, ``median_px`` and ``max_px``
    (valid points farther than 3 px from it, the median and largest distance).

    ``guide`` is passed to ``extract_file`` ("prior", a fit JSON), or "truth": a fit guide at the
    scene's own D, sigma0 and h0 with a narrow spread (2 % in D, 5 um in sigma0 and h0), the best a
    fit could hand back; ``extract`` overrides keys of the scene's ``extract`` section.  A photo
    where no beam is found has completeness 0 and ``None`` for the rest.
    """
    import json

    from ... import config as config_mod
    from ...workflow import synthetic_beam as sb
    if guide == "truth":
        med = config_mod.load(SPLIT_SCENE / "scene.yaml")["medium"]
        guide = Path(workdir) / "truth_fit.json"
        cov = np.diag([0.02, 5e-6, 5e-6]) ** 2  # internal coordinates: ln D, sigma0, h0
        guide.write_text(json.dumps({"estimates": {n: float(med[n]) for n in ("D", "sigma0", "h0")},
                                     "converged": True, "laplace_cov": cov.tolist()}))
    try:
        r = real_scene_case(workdir, scene_dir=SPLIT_SCENE, guide=guide, extract=extract)
    except NoBeamError:
        return {"completeness": 0.0, "points_over_3px": None, "median_px": None, "max_px": None, "rms_px": None}
    cl = r["centerline"]
    xy = np.column_stack([cl.x[cl.valid], cl.y[cl.valid]])
    d = np.min([sb.distance_to_polyline(xy, pc)[0] for pc in r["truth"]["pieces"]], axis=0) if len(xy) \
        else np.zeros(0)
    return {**r, "points_over_3px": int((d > 3.0).sum()), "median_px": float(np.median(d)) if len(d) else None,
            "max_px": float(d.max()) if len(d) else None}


def split_scene_photo_model_case(workdir: str | os.PathLike, sub_rays: int = 2048, seed: int = 0,
                                 background: str = "local", case: dict[str, Any] | None = None) -> dict[str, Any]:
    """The split scene's photo against the fit's photo model at the scene's own parameters.

    The committed photo (tests/data/split_scene) is extracted with the truth's fit guide
    (:func:`split_scene_case`; ``case``: that extraction already made in ``workdir``, not made
    again); at its CSV's points the photo model of the fit
    (:func:`pipeline.infer.photo_offset.extracted_centres`, with ``sub_rays`` laser sub-rays in
    place of the scene's 8192; the render and camera of :func:`pipeline.infer.image_offset.predict_offsets`)
    predicts where the extractor puts the centre. The fit compares the extraction with that
    prediction, not with the clean radiance's centre (the truth), which a photo does not hold
    (docs/extraction.md, "What the fit compares").

    Returns
    -------
    dict
        Over the valid points within 1 px of the truth where the model predicts a centre, along the
        normals (px): ``rms_px`` and ``median_px`` of extracted minus predicted, ``leg_means_px``
        (per clear stretch of ``visible``: dive, rise, dive, rise), ``rms_px_truth`` and
        ``leg_means_px_truth`` (extracted minus truth), ``model_leg_means_px`` (predicted minus
        truth: the photo's shift as the model sees it), ``n`` (points) and ``n_near``,
        ``scale`` (the model's exposure), ``background`` (its background's level: the photo's, per point or with
        ``background="global"`` one scale, or with ``"config"`` the config's;
        :func:`~pipeline.infer.photo_offset.extracted_centres`),
        ``seconds`` (the model), and the extraction's ``case``.
    """
    import time

    from ... import config as config_mod
    from ...infer.forward import ForwardModel
    from ...infer.image_offset import centerline_geometry, model_render_config
    from ...infer.photo_offset import extracted_centres

    workdir = Path(workdir)
    if case is None:
        case = split_scene_case(workdir, guide="truth")
    csv = workdir / "real_scene.csv"  # real_scene_case's name for it, with its sidecar
    geom = centerline_geometry(csv)
    cfg = config_mod.load(SPLIT_SCENE / "scene.yaml")
    theta = {n: float(cfg["medium"][n]) for n in ("D", "sigma0", "h0", "w_bottom")}
    cfg_k, cam_k = model_render_config(cfg, theta, 0, ForwardModel(cfg, coordinates="seen"), sub_rays=sub_rays)
    t0 = time.perf_counter()
    got = extracted_centres(cfg, cfg_k, cam_k, geom, csv, seed=seed, background=background)
    seconds = time.perf_counter() - t0
    xy, nrm = geom["seen"], geom["normal"]
    off, d = signed_offsets(xy, nrm, case["truth"]["pieces"])  # extracted minus truth
    near = d <= 1.0
    resid = -got["mu"]  # the extracted centre is the CSV point: minus the model's offset from it
    ok = near & np.isfinite(resid)

    def legs(v: np.ndarray, m: np.ndarray) -> list[float]:
        out = []
        for pc in case["truth"]["visible"]:
            sel = m & (xy[:, 0] >= pc[:, 0].min()) & (xy[:, 0] <= pc[:, 0].max())
            out.append(float(np.mean(v[sel])) if sel.any() else float("nan"))
        return out

    return {"rms_px": float(np.sqrt(np.mean(resid[ok] ** 2))) if ok.any() else float("nan"),
            "median_px": float(np.median(resid[ok])) if ok.any() else float("nan"),
            "leg_means_px": legs(resid, ok), "rms_px_truth": float(np.sqrt(np.mean(off[ok] ** 2))) if ok.any() else float("nan"),
            "leg_means_px_truth": legs(off, ok), "model_leg_means_px": legs(got["mu"] + off, ok),
            "n": int(ok.sum()), "n_near": int(near.sum()), "scale": float(got["scale"]),
            "background": got["background"], "seconds": seconds,
            "sub_rays": int(sub_rays), "case": case}


def bending_scene_case(workdir: str | os.PathLike, scene_dir: str | os.PathLike = BENDING_SCENE) -> dict[str, Any]:
    """Extract the committed widening-beam render (tests/data/bending_scene: its clean EXR and its
    photo) with ``extract_file``, the scene's config and no extract settings, and compare with its
    truth: the beam image's centre (:mod:`.image_centre`), not the central ray.

    Returns :func:`bench_render_case`'s dict: the figures of :func:`compare_to_render_truth` for
    ``clean`` and ``photo`` (with ``outside_image``), their centerlines and the truth (with
    ``central_ray``).
    """
    import json

    from ... import config as config_mod
    scene_dir, workdir = Path(scene_dir), Path(workdir)
    cfg_path = scene_dir / "scene.yaml"
    cfg = config_mod.load(cfg_path)
    raw = json.loads((scene_dir / "truth.json").read_text())
    truth = {k: [np.asarray(p, float) for p in raw[k]] for k in ("pieces", "visible", "others", "central_ray")}
    overlap = 2.0 * 2.3548 * float(extract_config(cfg.get("extract"))["beam_sigma_px"])  # two FWHM
    out: dict[str, Any] = {"config": str(cfg_path), "truth": truth, "overlap_px": overlap}
    return {**out, **_clean_and_photo(cfg, cfg_path, scene_dir / "clean.exr", scene_dir / "photo.jpg", truth,
                                      overlap, workdir)}

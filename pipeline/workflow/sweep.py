"""Parameter sweeps: expand a sweep file into per-point configs, then summarise the fitted points.

A sweep file (``configs/sweeps/<name>.yaml``) names a base config and lists changes by dotted key
paths into it (``medium.D``, ``laser.position[2]``, ``photo.read_noise``, ``camera.position[1]``,
``fit.parameters.D.lower``)::

    base: ../bouncing_330.yaml      # relative to the sweep file
    set:                            # applied to every point
      camera.width: 480
    grid:                           # cartesian product of the lists
      medium.D: [3.0e-10, 4.6e-10, 7.0e-10]
    random:                         # n draws (with a seed), crossed with the grid
      n: 4
      seed: 1
      keys:
        laser.position[2]: {dist: uniform, low: 0.030, high: 0.036}
        medium.D: {dist: loguniform, low: 2.0e-10, high: 9.0e-10}
    points:                         # explicit extra points
      - {medium.D: 5.0e-10}
    stages: fit                     # last stage: fit (MAP) or sample (posterior, interval coverage)
    image: photo                    # what the extractor reads: photo (JPEG) or render (EXR)

Each point's config is validated against ``configs/schema.json`` (``pipeline.config.validate``) when
the sweep is expanded, so a bad value fails before any job starts, naming the point and key.
The Snakefile runs simulate -> extract -> fit [-> sample] per point, each a separate file-based
job; :func:`summarise` then writes ``summary.csv`` (recovered vs true per fitted parameter,
interval coverage when sampled, timings from Snakemake's benchmark files, a status column marking
failed points) and ``report.html`` (matplotlib figures embedded as PNG).

CLI (``python -m pipeline.workflow.sweep``): ``list SWEEP``, ``config SWEEP POINT -o config.yaml``,
``summarise SWEEP --results DIR``.
"""

from __future__ import annotations

import argparse
import base64
import copy
import csv
import dataclasses
import html
import io
import itertools
import json
import math
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import jsonschema
import numpy as np
import yaml

from ..atomic import atomic_path, write_text
from ..config import read_yaml, resolve_paths, schema, validate
from ..errors import InputError

#: JSON Schema of a sweep file.
SWEEP_SCHEMA: dict = {
    "type": "object",
    "additionalProperties": False,
    "required": ["base"],
    "properties": {
        "name": {"type": "string", "pattern": "^[A-Za-z0-9_.-]+$"},
        "description": {"type": "string"},
        "base": {"type": "string", "description": "base config, relative to the sweep file"},
        "set": {"type": "object"},
        "grid": {"type": "object", "additionalProperties": {"type": "array", "minItems": 1}},
        "random": {
            "type": "object",
            "additionalProperties": False,
            "required": ["n", "keys"],
            "properties": {
                "n": {"type": "integer", "minimum": 1, "maximum": 100000},
                "seed": {"type": "integer", "minimum": 0, "default": 0},
                "keys": {"type": "object", "minProperties": 1, "additionalProperties": {
                    "type": "object", "additionalProperties": False, "required": ["dist"],
                    "properties": {
                        "dist": {"enum": ["uniform", "loguniform", "normal", "choice", "integer"]},
                        "low": {"type": "number"}, "high": {"type": "number"},
                        "mu": {"type": "number"}, "sigma": {"type": "number", "exclusiveMinimum": 0},
                        "values": {"type": "array", "minItems": 1},
                    }}},
            },
        },
        "points": {"type": "array", "items": {"type": "object", "minProperties": 1}},
        "stages": {"enum": ["fit", "sample"], "default": "fit"},
        "image": {"enum": ["photo", "render"], "default": "photo"},
        "truth": {"type": "object", "additionalProperties": {"type": ["string", "number"]},
                  "description": "fit parameter -> dotted config key (or a number) holding its true value"},
    },
}

#: Where the true value of each forward-model parameter sits in a scene config. The nuisance
#: offsets are relative to the config's laser and camera, which render the truth: zero.
DEFAULT_TRUTH: dict[str, str | float] = {
    "D": "medium.D", "sigma0": "medium.sigma0", "h0": "medium.h0", "w_bottom": "medium.w_bottom",
    "laser_dz": 0.0, "laser_tilt": 0.0, "camera_dx": 0.0, "camera_dz": 0.0,
}

_SEGMENT = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)$")


# ----------------------------------------------------------------------------- dotted keys
def parse_key(key: str) -> list[str | int]:
    """``"laser.position[2]"`` -> ``["laser", "position", 2]``.

    Raises
    ------
    InputError
        If the key is not dot-separated names, each optionally followed by ``[index]``.
    """
    if not isinstance(key, str) or not key:
        raise InputError(f"sweep key {key!r}: must be a dotted key path such as medium.D or laser.position[2].")
    out: list[str | int] = []
    for seg in key.split("."):
        m = _SEGMENT.match(seg)
        if not m:
            raise InputError(f"sweep key '{key}': '{seg}' is not a name with optional [index] "
                             f"(write e.g. medium.D or laser.position[2]).")
        out.append(m.group(1))
        out.extend(int(i) for i in re.findall(r"\[(\d+)\]", m.group(2)))
    return out


def _schema_child(node: dict | None, key: str | int) -> dict | None:
    if node is None:
        return None
    if isinstance(key, int):
        return node.get("items") if isinstance(node.get("items"), dict) else {}
    props = node.get("properties", {})
    if key in props:
        return props[key]
    ap = node.get("additionalProperties", True)
    return ap if isinstance(ap, dict) else ({} if ap is not False else None)


def get_key(cfg: Mapping, key: str, default: Any = None) -> Any:
    """Value at a dotted key path, or ``default`` where the path does not exist."""
    node: Any = cfg
    for k in parse_key(key):
        try:
            node = node[k]
        except (KeyError, IndexError, TypeError):
            return default
    return node


def set_key(cfg: dict, key: str, value: Any) -> None:
    """Set ``cfg[...]`` at a dotted key path, checking the path against the config schema.

    Missing sections are created; a list index must lie within the list in ``cfg`` or, when the
    config leaves that list to its default, within the schema's default list.

    Raises
    ------
    InputError
        For a key the schema does not know (naming the allowed keys), an index on a non-list,
        or an index out of range.
    """
    path = parse_key(key)
    node: Any = cfg
    sch: dict | None = schema()
    for depth, k in enumerate(path):
        last = depth == len(path) - 1
        where = ".".join(str(p) if isinstance(p, str) else f"[{p}]" for p in path[:depth]).replace(".[", "[") or "(top level)"
        child = _schema_child(sch, k)
        if isinstance(k, str):
            if not isinstance(node, dict):
                raise InputError(f"sweep key '{key}': {where} is not a section, cannot set '{k}' in it.")
            if child is None:
                allowed = ", ".join(sorted((sch or {}).get("properties", {})))
                raise InputError(f"sweep key '{key}': unknown key '{k}' in {where}; allowed keys are {allowed}.")
            if last:
                node[k] = copy.deepcopy(value)
                return
            if k not in node or node[k] is None:
                nxt = path[depth + 1]
                if isinstance(nxt, int):
                    if "default" not in (child or {}) or not isinstance(child["default"], list):
                        raise InputError(f"sweep key '{key}': {where}.{k} is not set in the base config and has no default list to index.")
                    node[k] = copy.deepcopy(child["default"])
                else:
                    node[k] = {}
            node = node[k]
        else:
            if not isinstance(node, list):
                raise InputError(f"sweep key '{key}': {where} is not a list, cannot index it with [{k}].")
            if k >= len(node):
                raise InputError(f"sweep key '{key}': index [{k}] is out of range; {where} has {len(node)} items.")
            if last:
                node[k] = copy.deepcopy(value)
                return
            node = node[k]
        sch = child


# ----------------------------------------------------------------------------- sweep files
@dataclass
class Sweep:
    """An expanded sweep: its name, source, settings and the points in order."""

    name: str
    path: Path
    base_path: Path
    stages: str
    image: str
    truth: dict[str, str | float]
    points: dict[str, dict[str, Any]] = field(default_factory=dict)   # point -> {dotted key: value}
    configs: dict[str, dict] = field(default_factory=dict)            # point -> full config
    description: str = ""
    #: the workflow's ``guided`` key (not a sweep-file key): each point is extracted again with its
    #: fit as guide and fitted again (pipeline.workflow.guided); the summary reads that second fit
    guided: bool = False

    @property
    def swept_keys(self) -> list[str]:
        """Every dotted key that varies between points, in first-seen order."""
        keys: list[str] = []
        for vals in self.points.values():
            keys.extend(k for k in vals if k not in keys)
        return keys


def _draw(spec: dict, rng: np.random.Generator, key: str, source: str) -> Any:
    d = spec["dist"]
    need = {"uniform": ("low", "high"), "loguniform": ("low", "high"), "integer": ("low", "high"),
            "normal": ("mu", "sigma"), "choice": ("values",)}[d]
    for n in need:
        if n not in spec:
            raise InputError(f"{source}: random.keys.{key}: dist {d} needs '{n}'.")
    if d in ("uniform", "loguniform", "integer") and not spec["low"] < spec["high"]:
        raise InputError(f"{source}: random.keys.{key}: low = {spec['low']} must be below high = {spec['high']}.")
    if d == "uniform":
        return float(rng.uniform(spec["low"], spec["high"]))
    if d == "loguniform":
        if spec["low"] <= 0:
            raise InputError(f"{source}: random.keys.{key}: loguniform needs low > 0, got {spec['low']}.")
        return float(math.exp(rng.uniform(math.log(spec["low"]), math.log(spec["high"]))))
    if d == "integer":
        return int(rng.integers(int(spec["low"]), int(spec["high"]) + 1))
    if d == "normal":
        return float(rng.normal(spec["mu"], spec["sigma"]))
    vals = spec["values"]
    return copy.deepcopy(vals[int(rng.integers(len(vals)))])


def _plain(v: Any) -> Any:
    """YAML/JSON-friendly scalars (numpy types out)."""
    if isinstance(v, np.generic):
        return v.item()
    return v


def load_sweep(path: str | Path) -> Sweep:
    """Read, check and expand a sweep file; every point's config is validated against the schema.

    Returns
    -------
    Sweep
        With ``points`` (the swept values per point) and ``configs`` (the full configs).

    Raises
    ------
    InputError
        Naming the sweep file (and the point and key) for a malformed file, an unknown key,
        a bad value or a point config that fails validation.
    """
    path = Path(path)
    data, root = read_yaml(path)
    if not isinstance(data, dict):
        raise InputError(f"{path}: a sweep file must be a YAML mapping.")
    errs = sorted(jsonschema.Draft202012Validator(SWEEP_SCHEMA).iter_errors(data), key=lambda e: len(e.absolute_path))
    if errs:
        e = errs[0]
        kp = ".".join(map(str, e.absolute_path)) or "(top level)"
        if e.validator == "additionalProperties":
            extra = sorted(set(e.instance) - set(e.schema.get("properties", {})))
            msg = f"unknown key '{extra[0]}' in {kp}; allowed keys are {', '.join(sorted(e.schema.get('properties', {})))}"
        else:
            msg = f"{kp}: {e.message}"
        raise InputError(f"{path}: {msg}.")
    if not any(k in data for k in ("grid", "random", "points")):
        raise InputError(f"{path}: a sweep needs at least one of grid, random or points.")
    base_path = Path(data["base"])
    if not base_path.is_absolute():
        base_path = (path.parent / base_path).resolve()
    if not base_path.is_file():
        raise InputError(f"{path}: base config {data['base']} not found (looked for {base_path}).")
    base, _ = read_yaml(base_path)
    if not isinstance(base, dict):
        raise InputError(f"{base_path}: a config must be a YAML mapping.")
    # files the base config names (an index table CSV, a calibration) are next to it, not next to
    # the point configs written elsewhere: made absolute before they are copied
    resolve_paths(base, base_path)
    name = data.get("name") or path.stem
    if not re.match(r"^[A-Za-z0-9_.-]+$", name):
        raise InputError(f"{path}: sweep name {name!r} may use only letters, digits, '_', '.', '-'.")
    common = copy.deepcopy(base)
    for k, v in (data.get("set") or {}).items():
        _set_checked(common, k, v, path, "set")
    combos: list[dict[str, Any]] = []
    grid = data.get("grid") or {}
    for k in grid:
        parse_key(k)
    gkeys = list(grid)
    grid_points = [dict(zip(gkeys, vals)) for vals in itertools.product(*(grid[k] for k in gkeys))] if gkeys else [{}]
    rnd = data.get("random")
    if rnd:
        rng = np.random.default_rng(int(rnd.get("seed", 0)))
        draws = [{k: _draw(spec, rng, k, str(path)) for k, spec in rnd["keys"].items()} for _ in range(int(rnd["n"]))]
        combos = [{**g, **d} for g in grid_points for d in draws]
    elif gkeys:
        combos = grid_points
    combos += [dict(p) for p in data.get("points") or []]
    width = max(3, len(str(len(combos) - 1)))
    sw = Sweep(name=name, path=path, base_path=base_path, stages=data.get("stages", "fit"),
               image=data.get("image", "photo"), truth={**DEFAULT_TRUTH, **(data.get("truth") or {})},
               description=data.get("description", ""))
    for i, vals in enumerate(combos):
        point = f"p{i:0{width}d}"
        cfg = copy.deepcopy(common)
        vals = {k: _plain(v) for k, v in vals.items()}
        for k, v in vals.items():
            _set_checked(cfg, k, v, path, f"point {point}")
        cfg["name"] = f"{name}_{point}"
        try:
            validate(cfg, f"{path} (point {point})")
        except InputError as exc:
            raise InputError(str(exc).rstrip(".") + f" [point {point}: {', '.join(f'{k} = {v!r}' for k, v in vals.items())}].") from None
        if sw.stages in ("fit", "sample") and "fit" not in cfg:
            raise InputError(f"{path}: point {point} has no fit section; put one in the base config or under set.")
        sw.points[point] = vals
        sw.configs[point] = cfg
    return sw


def _set_checked(cfg: dict, key: str, value: Any, path: Path, what: str) -> None:
    try:
        set_key(cfg, key, value)
    except InputError as exc:
        raise InputError(f"{path}: {what}: {exc}") from None


def write_point_config(sweep: Sweep, point: str, out: str | Path) -> Path:
    """Write one point's config (YAML, atomically); the swept values head it as a comment."""
    if point not in sweep.configs:
        raise InputError(f"{sweep.path}: no point '{point}'; the sweep has {', '.join(sweep.configs) or 'no points'}.")
    vals = ", ".join(f"{k} = {v!r}" for k, v in sweep.points[point].items())
    text = (f"# sweep {sweep.name}, point {point}: {vals}\n# generated from {sweep.path} by pipeline.workflow.sweep; base {sweep.base_path}\n"
            + yaml.safe_dump(sweep.configs[point], sort_keys=False, default_flow_style=None, width=110))
    out = Path(out)
    with atomic_path(out) as tmp:
        tmp.write_text(text)
        data, root = read_yaml(tmp)  # what is written must read back to the same valid config
        validate(data, str(out), root)
    return out


# ----------------------------------------------------------------------------- summary
def true_value(sweep: Sweep, point: str, param: str) -> float | None:
    """The true value of a fitted parameter at a point (``sweep.truth`` mapping), or None."""
    src = sweep.truth.get(param)
    if src is None:
        return None
    if isinstance(src, (int, float)):
        return float(src)
    v = get_key(sweep.configs[point], src)
    if v is None:  # left to the schema default
        node = schema()
        for k in parse_key(src):
            node = _schema_child(node, k) or {}
        v = node.get("default")
    return float(v) if isinstance(v, (int, float)) else None


def _benchmark_seconds(path: Path) -> float | None:
    """Wall seconds of a Snakemake benchmark TSV (column ``s``; the mean of repeats)."""
    try:
        rows = list(csv.DictReader(path.open(), delimiter="\t"))
        vals = [float(r["s"]) for r in rows if r.get("s") not in (None, "", "NA")]
        return float(np.mean(vals)) if vals else None
    except (OSError, KeyError, ValueError):
        return None


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _last_error(log: Path) -> str:
    try:
        lines = [ln.strip() for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    for ln in reversed(lines):
        if ln.startswith("rrte ") or "Error" in ln or "error" in ln:
            return ln[:300]
    return lines[-1][:300] if lines else ""


def stage_files(sweep: Sweep) -> list[tuple[str, str]]:
    """(stage, output file relative to the point folder) in pipeline order."""
    img = ("simulate", "photo.jpg" if sweep.image == "photo" else "render.exr")
    out = [img, ("extract", "centerline.csv"), ("fit", "fit.json")]
    if sweep.guided:
        out += [("extract_guided", "centerline_guided.csv"), ("fit_guided", "fit_guided.json")]
    if sweep.stages == "sample":
        out.append(("sample", "posterior.json"))
    return out


def fit_file(sweep: Sweep) -> str:
    """The fit a point's summary row, and its sampling, use: the guided one where there is one."""
    return "fit_guided.json" if sweep.guided else "fit.json"


def point_rows(sweep: Sweep, results: str | Path) -> tuple[list[dict[str, Any]], list[str]]:
    """One summary row per point, and the fitted parameter names (union over the points)."""
    results = Path(results)
    rows, params = [], []
    for point, vals in sweep.points.items():
        d = results / point
        row: dict[str, Any] = {"point": point}
        row.update(vals)
        status, times = "ok", {}
        for stage, fname in stage_files(sweep):
            bench = _benchmark_seconds(d / "benchmarks" / f"{stage}.tsv")
            if not (d / fname).is_file():
                err = _last_error(d / "logs" / f"{stage}.log")
                status = f"failed at {stage}" + (f": {err}" if err else "") if (d / "logs" / f"{stage}.log").exists() else f"not run ({stage} missing)"
                break
            times[stage] = bench
        row["status"] = status
        for stage, _ in stage_files(sweep):
            row[f"time_{stage}_s"] = times.get(stage)
        fit = _read_json(d / fit_file(sweep)) if status == "ok" else None
        post = _read_json(d / "posterior.json") if status == "ok" and sweep.stages == "sample" else None
        scales = {n: (p.get("scale") or "linear") for n, p in sweep.configs[point].get("fit", {}).get("parameters", {}).items()}
        if fit:
            row["fit_converged"] = bool(fit.get("converged"))
            for name, est in (fit.get("estimates") or {}).items():
                if name not in params:
                    params.append(name)
                row[f"{name}_fit"] = est
                sd = (fit.get("laplace_sd") or {}).get(name)
                if sd is not None and est is not None:
                    # laplace_sd is in the optimiser's coordinate: ln x for log-scale parameters
                    sd = abs(est) * sd if scales.get(name) == "log" else sd
                row[f"{name}_fit_sd"] = sd
        if fit and sweep.guided:
            # the first fit beside the guided one: what the extract <-> fit round changed
            for name, est in ((_read_json(d / "fit.json") or {}).get("estimates") or {}).items():
                row[f"{name}_fit_unguided"] = est
        if post:
            row["sample_converged"] = bool(post.get("converged"))
            for name, s in (post.get("parameters") or {}).items():
                if name not in params:
                    params.append(name)
                row[f"{name}_median"] = s.get("median")
                row[f"{name}_ci68_lo"], row[f"{name}_ci68_hi"] = (s.get("ci68") or [None, None])[:2]
                row[f"{name}_ci95_lo"], row[f"{name}_ci95_hi"] = (s.get("ci95") or [None, None])[:2]
        rows.append(row)
    for row in rows:
        for name in params:
            t = true_value(sweep, row["point"], name)
            row[f"{name}_true"] = t
            est = row.get(f"{name}_fit")
            row[f"{name}_rel_err"] = (est - t) / t if (est is not None and t not in (None, 0.0)) else None
            for lvl in ("68", "95"):
                lo, hi = row.get(f"{name}_ci{lvl}_lo"), row.get(f"{name}_ci{lvl}_hi")
                row[f"{name}_in_ci{lvl}"] = (lo <= t <= hi) if (t is not None and lo is not None and hi is not None) else None
    return rows, params


def _columns(sweep: Sweep, rows: list[dict], params: list[str]) -> list[str]:
    cols = ["point", "status"] + sweep.swept_keys
    for name in params:
        cols += [f"{name}_true", f"{name}_fit", f"{name}_fit_sd", f"{name}_rel_err"]
        if sweep.guided:
            cols.append(f"{name}_fit_unguided")
        if sweep.stages == "sample":
            cols += [f"{name}_median", f"{name}_ci68_lo", f"{name}_ci68_hi", f"{name}_ci95_lo", f"{name}_ci95_hi",
                     f"{name}_in_ci68", f"{name}_in_ci95"]
    cols += ["fit_converged"] + (["sample_converged"] if sweep.stages == "sample" else [])
    cols += [f"time_{s}_s" for s, _ in stage_files(sweep)]
    return cols


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return f"{v:.8g}"
    if isinstance(v, (list, dict)):
        return json.dumps(v)
    return str(v)


def _png(fig) -> str:
    import matplotlib.pyplot as plt
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _figures(sweep: Sweep, rows: list[dict], params: list[str]) -> list[tuple[str, str]]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figs = []
    ok = [r for r in rows if r["status"] == "ok"]
    for name in params:
        pts = [r for r in ok if r.get(f"{name}_true") is not None and r.get(f"{name}_fit") is not None]
        if not pts:
            continue
        t = np.array([r[f"{name}_true"] for r in pts], float)
        f = np.array([r[f"{name}_fit"] for r in pts], float)
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.6))
        lo, hi = float(min(t.min(), f.min())), float(max(t.max(), f.max()))
        pad = 0.05 * (hi - lo or abs(hi) or 1.0)
        a1.plot([lo - pad, hi + pad], [lo - pad, hi + pad], "k:", lw=1, label="recovered = true")
        if sweep.stages == "sample" and all(r.get(f"{name}_ci95_lo") is not None for r in pts):
            med = np.array([r[f"{name}_median"] for r in pts], float)
            l95 = np.array([r[f"{name}_ci95_lo"] for r in pts], float)
            h95 = np.array([r[f"{name}_ci95_hi"] for r in pts], float)
            a1.errorbar(t, med, yerr=[med - l95, h95 - med], fmt="o", ms=4, capsize=3, label="posterior median, 95 %")
        sd = np.array([r.get(f"{name}_fit_sd") if r.get(f"{name}_fit_sd") is not None else np.nan for r in pts], float)
        a1.errorbar(t, f, yerr=np.where(np.isfinite(sd), 2 * sd, 0.0), fmt="s", ms=4, mfc="none", capsize=2,
                    label="MAP, 2 Laplace sd")
        for r, x, y in zip(pts, t, f):
            a1.annotate(r["point"], (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7)
        a1.set_xlabel(f"true {name}")
        a1.set_ylabel(f"recovered {name}")
        a1.legend(fontsize=7)
        rel = (f - t) / np.where(t != 0, t, np.nan)
        a2.bar([r["point"] for r in pts], 100 * rel)
        a2.axhline(0, color="k", lw=0.8)
        a2.set_ylabel("(MAP - true) / true, %")
        a2.set_title(name, fontsize=9)
        a2.tick_params(axis="x", labelrotation=60, labelsize=7)
        figs.append((f"Recovered vs true: {name}", _png(fig)))
    stages = [s for s, _ in stage_files(sweep)]
    if rows:
        fig, ax = plt.subplots(figsize=(9, 3.2))
        bottom = np.zeros(len(rows))
        for s in stages:
            v = np.array([r.get(f"time_{s}_s") or 0.0 for r in rows], float)
            ax.bar([r["point"] for r in rows], v, bottom=bottom, label=s)
            bottom += v
        for i, r in enumerate(rows):
            if r["status"] != "ok":
                ax.annotate("failed", (i, bottom[i]), ha="center", va="bottom", color="red", fontsize=8)
        ax.set_ylabel("wall time, s (Snakemake benchmark)")
        ax.tick_params(axis="x", labelrotation=60, labelsize=7)
        ax.legend(fontsize=7)
        figs.append(("Timings per point and stage", _png(fig)))
    return figs


def summarise(sweep: Sweep, results: str | Path, csv_out: str | Path | None = None,
              html_out: str | Path | None = None) -> tuple[Path, Path]:
    """Write the sweep's summary CSV and HTML report page (atomically); return their paths.

    Parameters
    ----------
    sweep : Sweep
        From :func:`load_sweep`.
    results : path
        The sweep's results folder, holding one folder per point.
    csv_out, html_out : path, optional
        Default ``results/summary.csv`` and ``results/report.html``.
    """
    results = Path(results)
    csv_out = Path(csv_out) if csv_out else results / "summary.csv"
    html_out = Path(html_out) if html_out else results / "report.html"
    rows, params = point_rows(sweep, results)
    cols = _columns(sweep, rows, params)
    with atomic_path(csv_out) as tmp:
        with tmp.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(cols)
            for r in rows:
                w.writerow([_fmt(r.get(c)) for c in cols])
    n_ok = sum(r["status"] == "ok" for r in rows)
    parts = [f"<h1>Sweep {html.escape(sweep.name)}</h1>",
             f"<p>{html.escape(sweep.description)}</p>" if sweep.description else "",
             f"<p>Base config <code>{html.escape(str(sweep.base_path))}</code>; sweep file "
             f"<code>{html.escape(str(sweep.path))}</code>; stages up to <b>{sweep.stages}</b> on the {sweep.image}. "
             f"{n_ok} of {len(rows)} points finished.</p>"]
    if sweep.stages == "sample":
        cov = []
        for name in params:
            for lvl in ("68", "95"):
                v = [r[f"{name}_in_ci{lvl}"] for r in rows if r.get(f"{name}_in_ci{lvl}") is not None]
                if v:
                    cov.append(f"<tr><td>{html.escape(name)}</td><td>{lvl} %</td><td>{sum(v)}/{len(v)} = {sum(v) / len(v):.2f}</td></tr>")
        if cov:
            parts.append("<h2>Interval coverage</h2><table><tr><th>parameter</th><th>interval</th><th>contains the truth</th></tr>"
                         + "".join(cov) + "</table>")
    parts.append("<h2>Points</h2><table><tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in cols) + "</tr>")
    for r in rows:
        bad = r["status"] != "ok"
        cls = ' class="failed"' if bad else ""
        parts.append(f"<tr{cls}>" + "".join(f"<td>{html.escape(_fmt(r.get(c)))}</td>" for c in cols) + "</tr>")
    parts.append("</table>")
    for title, b64 in _figures(sweep, rows, params):
        parts.append(f"<h2>{html.escape(title)}</h2><img alt=\"{html.escape(title)}\" src=\"data:image/png;base64,{b64}\">")
    page = ("<!DOCTYPE html><html><head><meta charset=\"utf-8\"><title>Sweep " + html.escape(sweep.name) + "</title><style>"
            "body{font-family:sans-serif;margin:2em;max-width:1200px} table{border-collapse:collapse;font-size:12px}"
            "td,th{border:1px solid #ccc;padding:2px 6px} tr.failed td{background:#fdd} img{max-width:100%}"
            "</style></head><body>" + "\n".join(parts) + "</body></html>\n")
    write_text(html_out, page)
    return csv_out, html_out


# ----------------------------------------------------------------------------- CLI
def main(argv: Sequence[str] | None = None) -> int:
    """``python -m pipeline.workflow.sweep {list,config,summarise} ...``; exit 2 on bad input."""
    from ..errors import RrteError

    ap = argparse.ArgumentParser(prog="python -m pipeline.workflow.sweep", description="parameter sweeps of rrte configs")
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("list", help="print the points and their swept values")
    p.add_argument("sweep")
    p = sub.add_parser("config", help="write one point's config")
    p.add_argument("sweep")
    p.add_argument("point")
    p.add_argument("-o", "--output", required=True)
    p = sub.add_parser("summarise", help="summary CSV and report page of a sweep's results")
    p.add_argument("sweep")
    p.add_argument("--results", required=True, help="folder with one subfolder per point")
    p.add_argument("--csv")
    p.add_argument("--html")
    p.add_argument("--guided", action="store_true", help="the points were extracted and fitted again with their "
                   "fit as guide (the workflow's 'guided' key): summarise fit_guided.json")
    args = ap.parse_args(argv)
    try:
        sw = load_sweep(args.sweep)
        if args.cmd == "list":
            for point, vals in sw.points.items():
                print(point, json.dumps(vals))
        elif args.cmd == "config":
            write_point_config(sw, args.point, args.output)
        else:
            c, h = summarise(dataclasses.replace(sw, guided=args.guided), args.results, args.csv, args.html)
            print(f"{c}\n{h}")
    except RrteError as exc:
        print(f"pipeline.workflow.sweep {args.cmd}: {exc}", file=sys.stderr)
        return exc.exit_code
    return 0


if __name__ == "__main__":
    sys.exit(main())

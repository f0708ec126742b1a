"""Load, validate and complete a scene/experiment config.

One JSON Schema (``configs/schema.json``) is the single source of truth; the Snakefile validates
against the same file through ``snakemake.utils.validate``. Every problem becomes an
:class:`~pipeline.errors.InputError` whose message is one sentence naming the file, the line, the
key path and the allowed values.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import re
from functools import lru_cache
from pathlib import Path
from typing import Any, Sequence

import jsonschema
import numpy as np
import yaml

from .errors import InputError

#: the repository root: configs/ and data_synthetic/ sit beside the package
ROOT = Path(__file__).resolve().parent.parent
SCHEMA_PATH = ROOT / "configs" / "schema.json"
#: the default scene (laser at 3.30 cm), used by the benches and `rrte compile`
DEFAULT_CONFIG = ROOT / "configs" / "bouncing_330.yaml"


class _Loader(getattr(yaml, "CSafeLoader", yaml.SafeLoader)):  # libyaml's parser where built: 10x faster
    """YAML 1.1 reads ``4.6e-10`` (no dot) as a string; SI configs are full of such numbers."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:\d+\.?\d*|\.\d+)[eE][-+]?\d+$"),
    list("-+0123456789."),
)


@lru_cache(maxsize=1)
def schema() -> dict:
    """The config JSON Schema as a dict."""
    return json.loads(SCHEMA_PATH.read_text())


def _line_of(root: yaml.Node | None, path: list) -> int | None:
    """1-based line of the YAML node at ``path`` (or of its deepest existing parent)."""
    node, line = root, None
    if node is not None:
        line = node.start_mark.line + 1
    for key in path:
        if isinstance(node, yaml.MappingNode):
            for k, v in node.value:
                if k.value == key:
                    node, line = v, k.start_mark.line + 1
                    break
            else:
                return line
        elif isinstance(node, yaml.SequenceNode) and isinstance(key, int) and key < len(node.value):
            node = node.value[key]
            line = node.start_mark.line + 1
        else:
            return line
    return line


def _subschema(path: list) -> dict:
    node = schema()
    for key in path:
        if isinstance(key, int):
            node = node.get("items", {})
        else:
            node = node.get("properties", {}).get(key, {})
    return node


def _keypath(path: list) -> str:
    out = ""
    for key in path:
        out += f"[{key}]" if isinstance(key, int) else (f".{key}" if out else str(key))
    return out or "(top level)"


def _describe(err: jsonschema.ValidationError) -> tuple[list, str]:
    """Turn one jsonschema error into (key path, reason)."""
    path = list(err.absolute_path)
    sub = err.schema
    unit = ""
    desc = _subschema(path).get("description", "")
    if "," in desc and desc.rsplit(",", 1)[1].strip() in {"m", "s", "m^2/s", "1/m", "W", "rad"}:
        unit = " " + desc.rsplit(",", 1)[1].strip()
    v = err.validator
    if v == "additionalProperties":
        allowed = sorted(sub.get("properties", {}))
        extra = sorted(set(err.instance) - set(allowed))
        where = _keypath(path)
        return path + [extra[0]], (
            f"unknown key '{str(extra[0])[:QUOTE_CHARS]}' in {where}; allowed keys are {', '.join(allowed)}"
        )
    if v == "required":
        missing = err.message.split("'")[1]
        return path, f"missing required key '{missing}' in {_keypath(path)}"
    if v in {"minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum"}:
        lo = sub.get("minimum", sub.get("exclusiveMinimum"))
        hi = sub.get("maximum", sub.get("exclusiveMaximum"))
        lb = "(" if "exclusiveMinimum" in sub else "["
        rb = ")" if "exclusiveMaximum" in sub else "]"
        rng = f"{lb}{lo if lo is not None else '-inf'}, {hi if hi is not None else 'inf'}{rb}"
        return path, f"{_keypath(path)} = {_quote(err.instance)} is out of range; allowed {rng}{unit}"
    if v == "type":
        return path, f"{_keypath(path)} = {_quote(err.instance)} must be of type {sub['type']}"
    if v == "enum":
        return path, f"{_keypath(path)} = {_quote(err.instance)} must be one of {', '.join(map(str, sub['enum']))}"
    if v in {"minItems", "maxItems"}:
        return path, f"{_keypath(path)} must be a list of {sub.get('minItems')} numbers"
    if v == "pattern":
        return path, f"{_keypath(path)} = {_quote(err.instance)} may use only letters, digits, '_', '.', '-'"
    return path, f"{_keypath(path)}: {err.message[:2 * QUOTE_CHARS]}"


def _fill_defaults(cfg: dict, sch: dict) -> None:
    for key, sub in sch.get("properties", {}).items():
        if key not in cfg and "default" in sub:
            cfg[key] = copy.deepcopy(sub["default"])
        if isinstance(cfg.get(key), dict) and sub.get("type") == "object":
            _fill_defaults(cfg[key], sub)
        elif key not in cfg and sub.get("type") == "object" and not sub.get("required"):
            cfg[key] = {}
            _fill_defaults(cfg[key], sub)


def validate(cfg: Any, source: str = "<config>", root: yaml.Node | None = None) -> dict:
    """Validate ``cfg`` against the schema and the physical checks; return it with defaults filled.

    Raises
    ------
    InputError
        With one sentence: ``"<file>:<line>: <key path> ... allowed ..."``.
    """
    if not isinstance(cfg, dict):
        raise InputError(f"{source}: a config must be a YAML mapping of keys to values, got {type(cfg).__name__}.")
    _check_finite(cfg, source, root)
    validator = jsonschema.Draft202012Validator(schema())
    errors = sorted(validator.iter_errors(cfg), key=lambda e: (len(e.absolute_path), list(map(str, e.absolute_path))))
    if errors:
        path, reason = _describe(errors[0])
        line = _line_of(root, path)
        where = f"{source}:{line}" if line else source
        raise InputError(f"{where}: {reason}.")
    cfg = copy.deepcopy(cfg)
    _fill_defaults(cfg, schema())
    _physical_checks(cfg, source, root)
    return cfg


def _fail(source: str, root: yaml.Node | None, path: list, reason: str) -> None:
    line = _line_of(root, path)
    where = f"{source}:{line}" if line else source
    raise InputError(f"{where}: {reason}.")


def _physical_checks(cfg: dict, source: str, root: yaml.Node | None) -> None:
    tank, med, laser = cfg["tank"], cfg["medium"], cfg["laser"]
    if tank["liquid_height"] > tank["inner_height"]:
        _fail(source, root, ["tank", "liquid_height"],
              f"tank.liquid_height = {tank['liquid_height']} m is above the tank wall (tank.inner_height = {tank['inner_height']} m)")
    if med["model"] in {"series", "erf", "fick"}:
        if med["h0"] > tank["liquid_height"]:
            _fail(source, root, ["medium", "h0"],
                  f"medium.h0 = {med['h0']} m is above the liquid surface (tank.liquid_height = {tank['liquid_height']} m)")
        if med["w_top"] > med["w_bottom"]:
            _fail(source, root, ["medium", "w_top"],
                  f"medium.w_top = {med['w_top']} is denser than medium.w_bottom = {med['w_bottom']}; a heavy layer on top is not a stable stratification")
    if med["model"] in {"linear_n2", "sech"}:
        z = np.linspace(0.0, tank["liquid_height"], 65)
        if med["model"] == "linear_n2":
            n2 = med["n0"] ** 2 + med["n_slope"] * z
        else:
            n2 = (med["n0"] / np.cosh(med["alpha"] * (z - med["z_center"]))) ** 2
        if np.any(n2 < 1.0):
            _fail(source, root, ["medium", "n_slope" if med["model"] == "linear_n2" else "alpha"],
                  f"medium.{med['model']} gives n < 1 inside the liquid (min n = {math.sqrt(max(n2.min(), 0)):.4f}); allowed n >= 1")
    d = np.asarray(laser["direction"], float)
    if not np.all(np.isfinite(d)) or np.linalg.norm(d) == 0:
        _fail(source, root, ["laser", "direction"], "laser.direction must be a non-zero vector")
    p = np.asarray(laser["position"], float)
    if not _beam_enters_liquid(p, d / np.linalg.norm(d), tank):
        _fail(source, root, ["laser", "position"],
              f"the laser at {list(p)} pointing along {list(d)} never enters the liquid "
              f"(0 < x < {tank['inner_length']}, 0 < y < {tank['inner_width']}, 0 < z < {tank['liquid_height']} m)")
    tw, tb = tank["wall_thickness"], tank["bottom_thickness"]
    inside_outer = (-tw < p[0] < tank["inner_length"] + tw and -tw < p[1] < tank["inner_width"] + tw
                    and -tb < p[2] < tank["inner_height"])
    if inside_outer:
        _fail(source, root, ["laser", "position"],
              f"laser.position = {list(p)} is inside the tank; the laser must sit outside the glass")
    _check_index_table(cfg, source, root)
    tr = cfg["tracer"]
    if tr["max_length"] / tr["step"] > 5e8 and tr["method"] == "rk4":
        _fail(source, root, ["tracer", "step"],
              f"tracer.step = {tr['step']} m would need more than 5e8 RK4 steps for tracer.max_length = {tr['max_length']} m")


def _check_index_table(cfg: dict, source: str, root: yaml.Node | None) -> None:
    """``medium.index_table`` (or the built-in table) parses and covers the mass fractions the
    concentration profile reaches (w_bottom and w_top bound it: diffusion only mixes them);
    ``model: table`` has its ``medium.n_samples``, covering the liquid."""
    from .physics import index_table

    med = cfg["medium"]
    for key in ("index_table", "n_samples"):
        spec = med.get(key)
        if isinstance(spec, dict) and isinstance(spec.get("file"), str) \
                and not Path(spec["file"]).expanduser().is_absolute():
            return  # next to the config: checked by finish() once resolve_paths has made it absolute
    if med["model"] == "table":
        try:
            index_table.samples_from_medium(med, cfg["tank"]["liquid_height"])
        except InputError as exc:
            _fail(source, root, ["medium", "n_samples"], str(exc).rstrip("."))
    try:
        table = index_table.from_medium(med)
    except InputError as exc:
        _fail(source, root, ["medium", "index_table"], str(exc).rstrip("."))
    if med["model"] in {"series", "erf", "fick"}:
        for key in ("w_bottom", "w_top"):
            if not table.covers(med[key]):
                _fail(source, root, ["medium", key],
                      f"medium.{key} = {med[key]} is out of range of the index table ({table.source}); "
                      f"allowed {table.w_min:g}..{table.w_max:g}")


def _beam_enters_liquid(p: np.ndarray, d: np.ndarray, tank: dict) -> bool:
    """Does the straight line from ``p`` along ``d`` cross the liquid box (ignoring refraction)?"""
    lo = np.array([0.0, 0.0, 0.0])
    hi = np.array([tank["inner_length"], tank["inner_width"], tank["liquid_height"]])
    t0, t1 = 0.0, np.inf
    for i in range(3):
        if abs(d[i]) < 1e-300:
            if not lo[i] < p[i] < hi[i]:
                return False
            continue
        a, b = (lo[i] - p[i]) / d[i], (hi[i] - p[i]) / d[i]
        t0, t1 = max(t0, min(a, b)), min(t1, max(a, b))
    return t1 > t0


def read_yaml(path: str | Path) -> tuple[Any, yaml.Node | None]:
    """Parse a YAML file (numbers like ``4.6e-10`` read as floats); return (data, node tree).

    Raises
    ------
    InputError
        If the file is missing, unreadable or not well-formed YAML (naming the line).
    """
    path = Path(path)
    try:
        if path.stat().st_size > MAX_CONFIG_BYTES:
            raise InputError(f"{path}: config file is {path.stat().st_size} bytes; a config is at most "
                             f"{MAX_CONFIG_BYTES} bytes (is this the right file?).")
        text = path.read_text()
    except FileNotFoundError:
        raise InputError(f"{path}: config file not found.") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read config ({exc.__class__.__name__}).") from None
    try:
        return _parse(text, path)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"{path}:{mark.line + 1}" if mark else str(path)
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise InputError(f"{where}: malformed YAML ({problem}).") from None


#: a config is a few kB; anything this large is the wrong file (and would take minutes to check)
MAX_CONFIG_BYTES = 1_000_000
#: YAML values, as written and after alias expansion: a config has a few hundred; a "billion
#: laughs" expands to billions
MAX_CONFIG_NODES = 20_000
#: digits of an integer: beyond this it is a typo (and Python refuses to parse 4300+ digits)
MAX_INT_DIGITS = 40
#: characters of a value quoted in an error message
QUOTE_CHARS = 80


def _quote(value: Any) -> str:
    """``repr(value)``, cut to :data:`QUOTE_CHARS` characters."""
    text = repr(value)
    return text if len(text) <= QUOTE_CHARS else text[: QUOTE_CHARS - 3] + "..."


def _parse(text: str, path: Path) -> tuple[Any, yaml.Node | None]:
    """Compose the YAML node tree, refuse what :func:`_check_nodes` finds, then construct the data."""
    written = 0
    for _ in yaml.parse(text, Loader=_Loader):  # events are cheap; nodes (composed next) are not
        written += 1
        if written > MAX_CONFIG_NODES:
            raise InputError(f"{path}: the config has more than {MAX_CONFIG_NODES} YAML values; a config has a "
                             "few hundred (is this the right file?).")
    loader = _Loader(text)
    try:
        try:
            root = loader.get_single_node()
        except RecursionError:
            raise InputError(f"{path}: the YAML is nested too deeply to be a config.") from None
        if root is None:
            return None, None
        _check_nodes(root, path)
        try:
            return loader.construct_document(root), root
        except ValueError as exc:  # e.g. Python's limit on the digits of an integer
            raise InputError(f"{path}: a value cannot be read ({str(exc)[:QUOTE_CHARS]}).") from None
    finally:
        loader.dispose()


def _check_nodes(root: yaml.Node, path: Path) -> None:
    """Refuse alias bombs, duplicate keys and absurdly long integers, naming the line and key."""
    count = 0
    stack: list[tuple[yaml.Node, list]] = [(root, [])]
    while stack:
        node, keys = stack.pop()
        count += 1
        if count > MAX_CONFIG_NODES:
            raise InputError(f"{path}: the config expands to more than {MAX_CONFIG_NODES} YAML values "
                             "(aliases of aliases?); a config has a few hundred.")
        if isinstance(node, yaml.MappingNode):
            first: dict[Any, int] = {}
            for k, v in node.value:
                key = k.value if isinstance(k, yaml.ScalarNode) else None
                if key is not None and key != "<<":
                    line = k.start_mark.line + 1
                    if key in first:
                        raise InputError(f"{path}:{line}: key '{str(key)[:QUOTE_CHARS]}' in {_keypath(keys)} "
                                         f"appears twice (lines {first[key]} and {line}); remove one.")
                    first[key] = line
                stack.append((v, keys + [key]))
        elif isinstance(node, yaml.SequenceNode):
            stack.extend((v, keys + [i]) for i, v in enumerate(node.value))
        elif node.tag == "tag:yaml.org,2002:int":
            digits = sum(ch.isdigit() for ch in node.value)
            if digits > MAX_INT_DIGITS:
                raise InputError(f"{path}:{node.start_mark.line + 1}: {_keypath(keys)} is a {digits}-digit "
                                 f"integer; no config value has more than {MAX_INT_DIGITS} digits.")


def _check_finite(cfg: Any, source: str, root: yaml.Node | None) -> None:
    """Every number in the config is finite: NaN and infinity pass the schema's range checks."""
    stack: list[tuple[Any, list]] = [(cfg, [])]
    while stack:
        value, keys = stack.pop()
        if isinstance(value, dict):
            stack.extend((v, keys + [k]) for k, v in value.items())
        elif isinstance(value, (list, tuple)):
            stack.extend((v, keys + [i]) for i, v in enumerate(value))
        elif isinstance(value, float) and not math.isfinite(value):
            _fail(source, root, keys, f"{_keypath(keys)} = {value} is not a finite number")


def content_sha256(cfg: Any, drop: Sequence[str] = ()) -> str:
    """sha256 of a resolved config's content (canonical JSON), without the dotted keys in ``drop``."""
    cfg = copy.deepcopy(cfg)
    for key in drop:
        *parents, last = key.split(".")
        node = cfg
        for k in parents:
            node = node.get(k) if isinstance(node, dict) else None
        if isinstance(node, dict):
            node.pop(last, None)
    return hashlib.sha256(json.dumps(cfg, sort_keys=True, default=str).encode()).hexdigest()


def experiment_record(cfg: dict) -> dict:
    """What identifies the experiment a centerline was measured in (written to the extract
    sidecar, compared by fit and sample): its name, the sha256 of its config without the ``fit``
    section (the analysis, not the experiment), and its camera section."""
    return {"name": cfg.get("name"), "config_sha256": content_sha256(cfg, drop=("fit",)),
            "camera": cfg.get("camera")}


#: Keys of a config that name files; relative ones are relative to the config file
PATH_KEYS: tuple[tuple[str, ...], ...] = (("camera", "calibration_file"), ("medium", "index_table", "file"),
                                          ("medium", "n_samples", "file"))


def resolve_paths(cfg: dict, config_path: str | Path) -> dict:
    """Make every file named in ``cfg`` (:data:`PATH_KEYS`) absolute, relative to the config file.

    A relative path in a config means "next to this config", whichever directory a stage runs
    from. ``cfg`` is changed in place and returned; absolute paths and absent keys are left alone.
    """
    base = Path(config_path).resolve().parent
    for keys in PATH_KEYS:
        node = cfg
        for k in keys[:-1]:
            node = node.get(k) if isinstance(node, dict) else None
        if isinstance(node, dict) and isinstance(node.get(keys[-1]), str) and node[keys[-1]]:
            p = Path(node[keys[-1]]).expanduser()
            node[keys[-1]] = str(p if p.is_absolute() else base / p)
    return cfg


def load(path: str | Path) -> dict:
    """Read a YAML config file, validate it, fill defaults and resolve its paths.

    Parameters
    ----------
    path : str or Path
        The YAML file.

    Returns
    -------
    dict
        The validated config with every default made explicit and every file it names
        (:func:`resolve_paths`) absolute.
    """
    data, root = read_yaml(path)
    return finish(validate(data, str(path), root), path, root)


def finish(cfg: dict, config_path: str | Path, root: yaml.Node | None = None) -> dict:
    """:func:`resolve_paths`, then the checks that need the resolved files (the index table's CSV)."""
    resolve_paths(cfg, config_path)
    _check_index_table(cfg, str(config_path), root)
    return cfg

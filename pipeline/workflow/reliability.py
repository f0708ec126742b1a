"""Bad-input probes of every stage, and ``rrte bench reliability`` (issue 13).

A *probe* is one bad input given to an ``rrte`` command the way a user would give it; it passes
when the command exits with the promised code (2 bad input, 3 no beam found) and one line on
stderr that names the offending file, without a traceback, within a time limit. The probes run
in-process through :func:`pipeline.cli.main` (a subprocess would spend ~2 s on imports each);
those that need a process of their own (a second sampler holding the chain's lock, a full disk)
fork one. ``tests/test_bad_input.py`` runs every probe; :func:`bench_reliability` counts them:
``probes, clean_errors, tracebacks, wrong_exit_codes, silent_wrong_results, hangs,
unclear_messages`` and ``chains_lost_in_50_kills`` (:func:`kill_chain`).

The small experiment most probes start from (:func:`experiment`) is the default scene seen by a
320 x 200 camera: a render, its photo, the photo's centerline and a fit JSON at the truth.
"""

from __future__ import annotations

import contextlib
import io
import json
import multiprocessing
import os
import resource
import signal
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import yaml

from .. import config

#: seconds a probe may take before it counts as a hang
PROBE_TIMEOUT_S = 120.0

#: the fit section of the probe experiment (the physical forward model's parameters)
FIT_SECTION = {
    "parameters": {
        "D": {"prior": "loguniform", "lower": 1e-10, "upper": 2e-9, "scale": "log", "unit": "m^2/s"},
        "laser_dz": {"prior": "normal", "mu": 0.0, "sigma": 5e-4, "lower": -3e-3, "upper": 3e-3, "unit": "m"},
        "s_extra_px": {"prior": "loguniform", "lower": 1e-3, "upper": 2.0, "scale": "log", "unit": "px"}},
    "sampler": {"nwalkers": 8, "max_steps": 4, "check_every": 2},
}


class _Hang(BaseException):
    """Raised by the probe timer (a BaseException, so that no ``except Exception`` swallows it)."""


@dataclass
class Probe:
    """One bad input: ``setup(folder)`` writes the files and returns the ``rrte`` arguments."""

    name: str
    setup: Callable[[Path], list[str]]
    exit_code: int = 2
    #: text the message must contain (the offending file's name), None to skip that check
    names: str | None = None
    env: dict[str, str] = field(default_factory=dict)
    #: run in a forked child with this file-size limit (bytes): a full disk
    fsize_limit: int | None = None


# ----------------------------------------------------------------------------- the experiment
def _tiny_config() -> dict:
    raw, _ = config.read_yaml(config.DEFAULT_CONFIG)
    raw["name"] = "probe_tank"
    raw["camera"] = {"width": 320, "height": 200, "fx": 375.0}
    raw["render"] = {"sub_rays": 4}
    raw["fit"] = json.loads(json.dumps(FIT_SECTION))
    raw["fit"]["times"] = [raw["medium"]["time"]]
    return raw


def experiment(folder: Path) -> Path:
    """Build (once per folder) the probe experiment: ``exp.yaml``, ``photo.jpg``, ``c.csv`` (+ sidecar)
    and ``fit.json`` (the truth as a converged fit); return the folder."""
    folder.mkdir(parents=True, exist_ok=True)
    if (folder / "fit.json").exists():
        return folder
    from .. import cli

    cfg = _tiny_config()
    (folder / "exp.yaml").write_text(yaml.safe_dump(cfg))
    with contextlib.redirect_stdout(io.StringIO()):
        for argv in (["simulate", "exp.yaml", "-o", "render.exr", "--photo", "photo.jpg", "--quiet"],
                     ["extract", "photo.jpg", "-c", "exp.yaml", "-o", "c.csv"]):
            code = cli.main([a if a.startswith("-") or a in ("simulate", "extract") else str(folder / a)
                             for a in argv])
            if code != 0:
                raise RuntimeError(f"probe experiment: rrte {argv[0]} exited with {code}")
    fit = {"converged": True, "free": list(FIT_SECTION["parameters"]), "laplace_sd": None,
           "estimates": {"D": cfg["medium"]["D"], "laser_dz": 0.0, "s_extra_px": 0.1}}
    (folder / "fit.json").write_text(json.dumps(fit))
    return folder


def _config_text() -> str:
    return Path(config.DEFAULT_CONFIG).read_text()


def _write(folder: Path, name: str, data: str | bytes) -> Path:
    p = folder / name
    if isinstance(data, bytes):
        p.write_bytes(data)
    else:
        p.write_text(data)
    return p


# ----------------------------------------------------------------------------- probe builders
def _trace(name: str, text: str | bytes | Callable[[Path], Path]) -> Callable[[Path], list[str]]:
    """``rrte trace`` of a config file ``name`` with content ``text``."""
    def setup(d: Path) -> list[str]:
        p = text(d) if callable(text) else _write(d, name, text)
        return ["trace", str(p), "-o", str(d / "path.csv")]
    return setup


def _replace(old: str, new: str) -> str:
    base = _config_text()
    assert old in base, old
    return base.replace(old, new, 1)


def _alias_bomb() -> str:
    lines = ["a0: &a0 [x, x, x, x, x, x, x, x, x]"]
    for k in range(1, 9):
        lines.append(f"a{k}: &a{k} [" + ", ".join([f"*a{k - 1}"] * 9) + "]")
    body = "\n".join("  " + ln for ln in lines)
    return _config_text().replace("description:", f"x_anchors:\n{body}\ndescription: *a8\nold_description:", 1)


def _jpeg(arr: np.ndarray) -> bytes:
    from PIL import Image
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, "JPEG", quality=95)
    return buf.getvalue()


def _jpeg_claiming(width: int, height: int) -> bytes:
    """A small JPEG whose header (SOF0) claims ``width x height`` pixels."""
    data = bytearray(_jpeg(np.zeros((16, 16, 3), np.uint8)))
    i = data.find(b"\xff\xc0")
    struct.pack_into(">HH", data, i + 5, height, width)
    return bytes(data)


def _extract(name: str, image: Callable[[], bytes] | bytes, cfg: Callable[[Path], Path] | None = None):
    """``rrte extract`` of image file ``name`` with the probe experiment's config (or ``cfg``)."""
    def setup(d: Path) -> list[str]:
        img = _write(d, name, image() if callable(image) else image)
        c = cfg(d) if cfg else _experiment_config(d)
        return ["extract", str(img), "-c", str(c), "-o", str(d / "c.csv")]
    return setup


def _experiment_config(d: Path, **changes: Any) -> Path:
    cfg = _tiny_config()
    for key, value in changes.items():
        sec, k = key.split("__")
        cfg[sec][k] = value
    p = d / "exp.yaml"
    p.write_text(yaml.safe_dump(cfg))
    return p


def _no_camera(d: Path) -> Path:
    cfg = _tiny_config()
    del cfg["camera"]
    p = d / "nocam.yaml"
    p.write_text(yaml.safe_dump(cfg))
    return p


def _photo(kind: str) -> bytes:
    rng = np.random.default_rng(0)
    shape = (200, 320, 3)
    if kind == "black":
        return _jpeg(np.zeros(shape, np.uint8))
    if kind == "white":
        return _jpeg(np.full(shape, 255, np.uint8))
    return _jpeg(rng.integers(0, 256, shape, dtype=np.uint8))


def _fit(csv_text: str | None = None, n_csv: int = 1, exp: Path | None = None) -> Callable[[Path], list[str]]:
    def setup(d: Path) -> list[str]:
        csvs = []
        for k in range(n_csv):
            csvs.append(_write(d, f"c{k}.csv", csv_text) if csv_text is not None else exp / "c.csv")
        return ["fit", *map(str, csvs), "-c", str(_experiment_config(d)), "-o", str(d / "fit.json")]
    return setup


CSV_HEADER = "s_px,x_px,y_px,x_undist_px,y_undist_px,sx_px,sy_px,width_px,intensity,flags\n"


def probes(exp: Path) -> list[Probe]:
    """Every probe, on the probe experiment in ``exp`` (see :func:`experiment`)."""
    def other_experiment(d: Path) -> list[str]:
        # the experiment's centerline, its sidecar saying it was measured in another tank
        csv = _write(d, "c.csv", (exp / "c.csv").read_text())
        side = json.loads((exp / "c.json").read_text())
        side["experiment"] = {**side["experiment"], "name": "other_tank"}
        _write(d, "c.json", json.dumps(side))
        return ["fit", str(csv), "-c", str(exp / "exp.yaml"), "-o", str(d / "fit.json")]

    def other_config(d: Path) -> list[str]:
        csv = _write(d, "c.csv", (exp / "c.csv").read_text())
        _write(d, "c.json", (exp / "c.json").read_text())
        return ["fit", str(csv), "-c", str(_experiment_config(d, medium__h0=0.031)), "-o", str(d / "fit.json")]

    def sample(d: Path, out: str = "chain.h5", fit: str | None = None, cfg: Path | None = None) -> list[str]:
        return ["sample", str(exp / "c.csv"), "-c", str(cfg or exp / "exp.yaml"), "--fit", fit or str(exp / "fit.json"),
                "-o", str(d / out), "--workers", "1", "--no-progress"]

    def sample_other_config(d: Path) -> list[str]:
        from .. import cli
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            cli.main(sample(d, "mine.h5"))  # a chain of this experiment (4 steps)
        cfg = _tiny_config()
        cfg["fit"]["parameters"]["laser_dz"]["sigma"] = 1e-3  # another prior: another posterior
        (d / "other.yaml").write_text(yaml.safe_dump(cfg))
        return sample(d, "mine.h5", cfg=d / "other.yaml")

    def sample_not_hdf5(d: Path) -> list[str]:
        _write(d, "notes.h5", "my notes, not a chain\n")
        return sample(d, "notes.h5")

    def sample_fit_dir(d: Path) -> list[str]:
        (d / "fitdir").mkdir()
        return sample(d, fit=str(d / "fitdir"))

    def sample_locked(d: Path) -> list[str]:
        _hold_lock(d / "chain.h5")
        return sample(d)

    def calibration_not_yaml(d: Path) -> Path:
        _write(d, "passwd.yaml", "root:x:0:0:root:/root:/bin/bash\ndaemon:x:1:1::/usr/sbin:/usr/sbin/nologin\n")
        return _experiment_config(d, camera__calibration_file=str(d / "passwd.yaml"))

    def disk_full(d: Path) -> list[str]:
        _write(d, "ok.yaml", _config_text())
        return ["trace", str(d / "ok.yaml"), "-o", str(d / "path.csv")]

    def photo() -> bytes:
        return (exp / "photo.jpg").read_bytes()

    cfg_probes = [
        ("config_unknown_key", _replace("tank:\n", "tank:\n  colour: blue\n"), "bad.yaml:"),
        ("config_wrong_type", _replace("D: 4.6e-10", "D: fast"), "bad.yaml:"),
        ("config_negative_D", _replace("D: 4.6e-10", "D: -4.6e-10"), "bad.yaml:"),
        ("config_w_above_1", _replace("w_bottom: 0.60", "w_bottom: 1.6"), "bad.yaml:"),
        ("config_missing_section", "\n".join(ln for ln in _config_text().split("\nmedium:")[0].splitlines()) + "\n",
         "bad.yaml"),
        ("config_yaml_syntax", _replace("D: 4.6e-10", "D: [4.6e-10"), "bad.yaml:"),
        ("config_empty", "", "bad.yaml"),
        ("config_non_utf8", _config_text().encode() + b"# \xff\xfe\n", "bad.yaml"),
        ("config_python_tag", _replace("D: 4.6e-10", "D: !!python/object/apply:os.system ['true']"), "bad.yaml"),
        ("config_nan_rtol", _replace("rtol: 1.0e-10", "rtol: .nan"), "bad.yaml:29: tracer.rtol"),
        ("config_nan_atol", _replace("atol: 1.0e-12", "atol: .nan"), "bad.yaml:30: tracer.atol"),
        ("config_nan_glass_index", _replace("glass_index: 1.5168", "glass_index: .nan"), "tank.glass_index"),
        ("config_nan_wavelength", _replace("wavelength: 5.32e-7", "wavelength: .nan"), "laser.wavelength"),
        ("config_nan_position", _replace("position: [-0.05,", "position: [.nan,"), "bad.yaml:23: laser.position[0]"),
        ("config_nan_inner_height", _replace("inner_height: 0.15", "inner_height: .nan"), "tank.inner_height"),
        ("config_nan_D", _replace("D: 4.6e-10", "D: .nan"), "bad.yaml:20: medium.D"),
        ("config_inf_D", _replace("D: 4.6e-10", "D: 1.0e999"), "bad.yaml:20: medium.D"),
        ("config_duplicate_key", _replace("  D: 4.6e-10\n", "  D: 4.6e-10\n  D: 5.0e-10\n"), "lines 20 and 21"),
        ("config_alias_bomb", _alias_bomb(), "bad.yaml"),
        ("config_huge", _config_text() + "junk: [" + ", ".join(["1"] * 600_000) + "]\n", "bad.yaml"),
        ("config_5000_digit_integer", _replace("time: 86400.0", "time: " + "9" * 5000), "bad.yaml:21: medium.time"),
        ("config_long_value", _replace("model: series", "model: " + "s" * 100_000), "bad.yaml:15: medium.model"),
    ]
    out = [Probe(n, _trace("bad.yaml", t), names=s) for n, t, s in cfg_probes]
    out += [
        Probe("config_is_a_directory", lambda d: (d / "cfg.yaml").mkdir() or ["trace", str(d / "cfg.yaml"), "-o",
                                                                                str(d / "p.csv")], names="cfg.yaml"),
        Probe("config_missing_file", lambda d: ["trace", str(d / "none.yaml"), "-o", str(d / "p.csv")],
              names="none.yaml"),
        Probe("image_truncated_jpeg", _extract("photo.jpg", lambda: photo()[: len(photo()) // 2]), names="photo.jpg"),
        Probe("image_empty", _extract("photo.jpg", b""), names="photo.jpg"),
        Probe("image_text_as_jpeg", _extract("photo.jpg", b"hello, I am text\n" * 20), names="photo.jpg"),
        Probe("image_greyscale", _extract("photo.png", lambda: _png(np.zeros((200, 320), np.uint8))),
              names="photo.png"),
        Probe("image_1x1", _extract("photo.png", lambda: _png(np.zeros((1, 1, 3), np.uint8))), names="photo.png"),
        Probe("image_wrong_size", _extract("photo.jpg", lambda: _jpeg(np.zeros((100, 160, 3), np.uint8))),
              names="photo.jpg"),
        Probe("image_96_MP_header", _extract("big.jpg", _jpeg_claiming(12000, 8000)), names="big.jpg"),
        Probe("image_over_pixel_limit", _extract("big.jpg", _jpeg_claiming(12000, 10000),
                                                 cfg=_no_camera),
              names="big.jpg"),
        Probe("image_all_black", _extract("black.jpg", lambda: _photo("black")), exit_code=3, names="black.jpg"),
        Probe("image_all_white", _extract("white.jpg", lambda: _photo("white")), exit_code=3, names="white.jpg"),
        Probe("image_noise", _extract("noise.jpg", lambda: _photo("noise")), exit_code=3, names="noise.jpg"),
        Probe("calibration_file_not_yaml", _extract("photo.jpg", photo, cfg=calibration_not_yaml),
              names="passwd.yaml"),
        Probe("csv_empty", _fit(""), names="c0.csv"),
        Probe("csv_header_only", _fit(CSV_HEADER), names="c0.csv"),
        Probe("csv_nan", _fit(CSV_HEADER + "0,1,2,1,2,0.5,0.5,3,1,0\n1,nan,2,2,2,0.5,0.5,3,1,0\n"
                              "2,3,2,3,2,0.5,0.5,3,1,0\n"), names="c0.csv"),
        Probe("csv_count_differs_from_fit_times", _fit(n_csv=2, exp=exp), names="exp.yaml"),
        Probe("csv_of_another_experiment", other_experiment, names="c.csv"),
        Probe("csv_of_another_config", other_config, names="c.csv"),
        Probe("sample_fit_is_a_directory", sample_fit_dir, names="fitdir"),
        Probe("sample_output_not_hdf5", sample_not_hdf5, names="notes.h5"),
        Probe("sample_chain_of_another_config", sample_other_config, names="mine.h5"),
        Probe("sample_chain_being_written", sample_locked, names="is being written by process"),
        Probe("disk_full", disk_full, names="path.csv", fsize_limit=4096),
    ]
    return out


def _png(arr: np.ndarray) -> bytes:
    import cv2
    ok, buf = cv2.imencode(".png", arr)
    if not ok:
        raise RuntimeError("probe: cannot encode a PNG")
    return buf.tobytes()


# ----------------------------------------------------------------------------- helpers run in children
_HOLDERS: list[Any] = []


def _lock_holder(path: str, ready: Any, stop: Any) -> None:
    from ..infer.chain import locked
    with locked(path):
        ready.set()
        stop.wait(PROBE_TIMEOUT_S)


def _hold_lock(path: Path) -> None:
    """Start a process that holds the chain's lock until :func:`_release_locks`."""
    ctx = multiprocessing.get_context("fork")
    ready, stop = ctx.Event(), ctx.Event()
    p = ctx.Process(target=_lock_holder, args=(str(path), ready, stop), daemon=True)
    p.start()
    if not ready.wait(30):
        raise RuntimeError("probe: the lock holder did not start")
    _HOLDERS.append((p, stop))


def _release_locks() -> None:
    while _HOLDERS:
        p, stop = _HOLDERS.pop()
        stop.set()
        p.join(30)


def _in_child(argv: list[str], fsize_limit: int, err_path: str) -> None:
    """Run ``rrte argv`` with a file-size limit (writes past it fail with EFBIG, as on a full disk)."""
    from .. import cli
    with open(err_path, "w") as err, contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # the error, not the signal that kills
        resource.setrlimit(resource.RLIMIT_FSIZE, (fsize_limit, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
        code = cli.main(argv)
    os._exit(code)


# ----------------------------------------------------------------------------- running
def run_probe(probe: Probe, folder: Path, timeout: float = PROBE_TIMEOUT_S) -> dict[str, Any]:
    """Run one probe in ``folder``; return its exit code, message and ``outcome``.

    ``outcome`` is ``clean`` (the expected exit code and one line naming the file), ``traceback``
    (an internal error or a traceback), ``silent_wrong_result`` (exit 0), ``wrong_exit_code``,
    ``unclear_message`` (the file is not named, or more than one line) or ``hang``.
    """
    from .. import cli

    folder.mkdir(parents=True, exist_ok=True)
    err, code, hang, escaped = io.StringIO(), None, False, None
    old_env = {k: os.environ.get(k) for k in probe.env}
    os.environ.update(probe.env)
    t0 = time.perf_counter()
    try:
        argv = probe.setup(folder)
        if probe.fsize_limit is not None:
            ctx = multiprocessing.get_context("fork")
            p = ctx.Process(target=_in_child, args=(argv, probe.fsize_limit, str(folder / "stderr.txt")))
            p.start()
            p.join(timeout)
            if p.is_alive():
                p.kill()
                p.join()
                hang = True
            code = p.exitcode
            err.write((folder / "stderr.txt").read_text() if (folder / "stderr.txt").exists() else "")
        else:
            def alarm(signum, frame):
                raise _Hang()
            previous = signal.signal(signal.SIGALRM, alarm)
            signal.setitimer(signal.ITIMER_REAL, timeout)
            try:
                with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                    code = cli.main(argv)
            except _Hang:
                hang = True
            except BaseException as exc:  # noqa: BLE001 -- what escapes main is a defect to count
                escaped = f"{exc.__class__.__name__}: {exc}"
            finally:
                signal.setitimer(signal.ITIMER_REAL, 0)
                signal.signal(signal.SIGALRM, previous)
    finally:
        _release_locks()
        for k, v in old_env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    message = err.getvalue().strip()
    if hang:
        outcome = "hang"
    elif escaped is not None or "Traceback" in message or "internal error" in message:
        outcome = "traceback"
    elif code == 0:
        outcome = "silent_wrong_result"
    elif code != probe.exit_code:
        outcome = "wrong_exit_code"
    elif (probe.names is not None and probe.names not in message) or len(message.splitlines()) != 1:
        outcome = "unclear_message"
    else:
        outcome = "clean"
    return {"name": probe.name, "expected": probe.exit_code, "exit_code": code, "message": message or escaped,
            "outcome": outcome, "time_s": time.perf_counter() - t0}


# ----------------------------------------------------------------------------- the chain under SIGKILL
class SlowGauss:
    """A correlated 2-D Gaussian log density that costs ``delay`` seconds an evaluation (a step
    lasts a few ms, so kills land anywhere in a step or a checkpoint); deterministic values."""

    MEAN = np.array([1.0, -2.0])
    PREC = np.linalg.inv(np.array([[1.0, 0.8], [0.8, 1.0]]))

    def __init__(self, delay: float = 2e-4):
        self.delay = delay

    def __call__(self, x: np.ndarray) -> float:
        if self.delay:
            time.sleep(self.delay)
        d = np.asarray(x) - self.MEAN
        return float(-0.5 * d @ self.PREC @ d)


#: a capped run (the stopping rule never fires), so its final length is exactly max_steps
KILL_RUN = {"nwalkers": 8, "max_steps": 600, "check_every": 100, "target_tau": 1e9, "progress": False, "seed": 3}


def _gauss_params():
    from ..infer.priors import Parameter, ParameterSet
    return ParameterSet([Parameter(f"x{i}", "", -20.0, 20.0) for i in range(2)])


def _sample(path: Path, overhead: float, delay: float = 2e-4):
    from ..infer.sample import sample_posterior
    return sample_posterior(SlowGauss(delay), _gauss_params(), SlowGauss.MEAN, backend_path=path,
                            checkpoint_overhead=overhead, **KILL_RUN)


def kill_chain(folder: Path, kills: int = 50, seed: int = 0) -> dict[str, Any]:
    """SIGKILL a short sampler run ``kills`` times at random instants, resuming it each time.

    Checkpoints are made to take about half the time (``overhead`` 1), so that many kills land
    inside a write or a rename. Returns the chain lengths seen after each kill (``lengths``), how
    many kills left a torn temporary file (``torn_writes``), ``chains_lost`` (kills after which the
    chain did not open, or lost steps a checkpoint had saved, or differed from the uninterrupted
    chain), ``final_steps`` and ``identical`` (the chain finished after the kills is, step for
    step, the chain of an uninterrupted run with the same seed).
    """
    from ..errors import InputError
    from ..infer.chain import Chain

    folder.mkdir(parents=True, exist_ok=True)
    ref = folder / "uninterrupted.h5"
    # timed with the killed runs' own checkpoint overhead, so that the kills' waits (at most
    # t_full / kills each, t_full / 2 in all on average) stay below one whole run however fast or
    # loaded the machine is: the kills interrupt the run instead of arriving after it finished
    t = time.perf_counter()
    _sample(ref, 1.0)
    t_full = time.perf_counter() - t
    want = Chain.open(ref, 8, 2).chain
    path = folder / "killed.h5"
    rng = np.random.default_rng(seed)
    ctx = multiprocessing.get_context("fork")
    lengths: list[int] = []
    torn = lost = 0
    for _ in range(kills):
        p = ctx.Process(target=_sample, args=(path, 1.0))
        p.start()
        time.sleep(rng.uniform(0.0, t_full / kills))
        p.kill()  # SIGKILL: no cleanup of any kind
        p.join()
        torn += any(f.name.startswith(f".{path.name}.") for f in folder.iterdir())
        if not path.exists():
            continue
        try:
            c = Chain.open(path, 8, 2)
        except InputError:
            lost += 1
            path.unlink()
            continue
        if (lengths and c.iteration < lengths[-1]) or not np.array_equal(c.chain, want[: c.iteration]):
            lost += 1
        lengths.append(c.iteration)
    post = _sample(path, 0.05, delay=0.0)
    got = Chain.open(path, 8, 2).chain
    return {"kills": kills, "lengths": lengths, "torn_writes": torn, "chains_lost": lost,
            "final_steps": post.summary["n_steps"], "resumed": post.summary["resumed"],
            "identical": bool(np.array_equal(got, want)),
            "stale_parts_left": sum(f.name.startswith(f".{path.name}.") for f in folder.iterdir())}


# ----------------------------------------------------------------------------- the bench
def bench_reliability(folder: str | os.PathLike | None = None) -> dict[str, Any]:
    """``rrte bench reliability``: every probe, and the chain killed 50 times (module docstring)."""
    import tempfile

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="rrte-reliability-") as tmp:
        base = Path(folder) if folder else Path(tmp)
        exp = experiment(base / "experiment")
        results = [run_probe(p, base / p.name) for p in probes(exp)]
        kill = kill_chain(base / "kills")
    counts = {o: sum(r["outcome"] == o for r in results)
              for o in ("clean", "traceback", "wrong_exit_code", "silent_wrong_result", "hang", "unclear_message")}
    return {"probes": len(results), "clean_errors": counts["clean"], "tracebacks": counts["traceback"],
            "wrong_exit_codes": counts["wrong_exit_code"], "silent_wrong_results": counts["silent_wrong_result"],
            "hangs": counts["hang"], "unclear_messages": counts["unclear_message"],
            "chains_lost_in_50_kills": kill["chains_lost"] + (not kill["identical"]) + (kill["final_steps"] != 600),
            "kill_torn_writes": kill["torn_writes"], "time_s": time.perf_counter() - t0,
            "failures": [r for r in results if r["outcome"] != "clean"]}

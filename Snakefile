# rrte workflow: every stage is an `rrte` subcommand; rules stay small, logic lives in pipeline/.
#
#   snakemake --cores 2                       the default: the paper's scenes rendered, the photo
#                                             series of data_synthetic/ extracted, fitted, sampled
#                                             and reported into results/
#   snakemake --cores 2 synthetic             regenerate data_synthetic/<series>/ (pipeline/workflow/synthetic.py)
#   snakemake --cores 2 --keep-going --config sweeps='[d_three]'
#                                             a parameter sweep (configs/sweeps/d_three.yaml)
#   snakemake --profile profiles/slurm ...    scale out (profiles/*/config.v9+.yaml)
#
# Paths in configs/workflow.yaml (experiment dirs, sweep_dir, synthetic_dir) are relative to this
# file's folder; results go to `results` relative to the working directory (--directory).
# With `guided: true` (configs/workflow.yaml) every photo is extracted again with the first fit's MAP
# curve as guide and fitted again (pipeline/workflow/guided.py); sample and report use the guided
# centerlines and fit.
# Outputs are written atomically by the CLI; a killed run resumes with --rerun-incomplete, and
# the emcee chain continues from its HDF5 backend (kept outside Snakemake's outputs, see sample).
import dataclasses
import os
from pathlib import Path

from snakemake.exceptions import WorkflowError
from snakemake.utils import validate

from pipeline.config import SCHEMA_PATH, load as load_config
from pipeline.errors import InputError
from pipeline.workflow import guided as guided_mod
from pipeline.workflow import sweep as sweepmod
from pipeline.workflow import synthetic as synthetic_mod

REPO = Path(workflow.basedir)

configfile: str(REPO / "configs" / "workflow.yaml")
validate(config, str(REPO / "configs" / "workflow.schema.json"))


def _repo_path(p):
    p = Path(p)
    return p if p.is_absolute() else REPO / p


def _check(path):
    """Validate a scene/experiment config against configs/schema.json (the CLI's own checks)."""
    try:
        return load_config(path)
    except InputError as exc:
        raise WorkflowError(f"config check failed: {exc}")


RESULTS = config["results"]
SYN = _repo_path(config["synthetic_dir"])
SYN_SERIES = list(config["synthetic"])
N_SYN_PHOTOS = 3
N_SYN_VIEWS = synthetic_mod.N_VIEWS
_unknown = sorted(set(SYN_SERIES) - set(synthetic_mod.EXPERIMENTS))
if _unknown:
    raise WorkflowError(f"configs/workflow.yaml: synthetic: {_unknown[0]!r} is not a series of pipeline/workflow/synthetic.py ({', '.join(synthetic_mod.EXPERIMENTS)}).")
SCENES = list(config["scenes"])
EXPERIMENTS = {e["name"]: e for e in config["experiments"]}
SAMPLE = config["sample"]
DO_REPORT = config["report"]
GUIDED = config["guided"]

for _s in SCENES:
    _check(REPO / "configs" / f"{_s}.yaml")
for _name, _e in EXPERIMENTS.items():
    _e["dir"] = str(_repo_path(_e["dir"]))
    _e["config_path"] = str(Path(_e["dir"]) / _e.get("config", "experiment.yaml"))
    # data_synthetic configs not generated yet come from the synthetic rules; all others must exist
    if Path(_e["config_path"]).exists() or not Path(_e["config_path"]).is_relative_to(SYN):
        _check(_e["config_path"])
    _ft = _e.get("truth")
    _e["truth_path"] = str(Path(_e["dir"]) / _ft) if _ft else None
_clash = (set(SCENES) & set(EXPERIMENTS)) | ({"sweeps", "synthetic"} & (set(SCENES) | set(EXPERIMENTS)))
if _clash:
    raise WorkflowError(f"configs/workflow.yaml: the names {sorted(_clash)} are used twice (scenes, experiments, 'sweeps'); results/<name>/ must be unique.")

SWEEPS = {}
for _n in config["sweeps"]:
    _p = _repo_path(config["sweep_dir"]) / f"{_n}.yaml"
    try:
        SWEEPS[_n] = sweepmod.load_sweep(_p)
    except InputError as exc:
        raise WorkflowError(f"sweep check failed: {exc}")
    if SWEEPS[_n].name != _n:
        raise WorkflowError(f"{_p}: name: {SWEEPS[_n].name!r} differs from the file name {_n!r}.")
    SWEEPS[_n] = dataclasses.replace(SWEEPS[_n], guided=GUIDED)



wildcard_constraints:
    scene="|".join(SCENES) or "NO_SCENE",
    exp="|".join(EXPERIMENTS) or "NO_EXPERIMENT",
    sweep="|".join(SWEEPS) or "NO_SWEEP",
    series="|".join(SYN_SERIES) or "NO_SERIES",
    point=r"p\d+",
    k=r"\d+",


def experiment_targets():
    out = []
    for e in EXPERIMENTS:
        out.append(f"{RESULTS}/{e}/report.html" if DO_REPORT else f"{RESULTS}/{e}/posterior.json")
    return out


def sweep_targets():
    return [f"{RESULTS}/sweeps/{s}/{f}" for s in SWEEPS for f in ("summary.csv", "report.html")]


rule all:
    input:
        expand(f"{RESULTS}/{{scene}}/path.csv", scene=SCENES),
        expand(f"{RESULTS}/{{scene}}/preview.png", scene=SCENES),
        experiment_targets(),
        sweep_targets(),


# ------------------------------------------------------------------ the paper's scenes
rule trace:
    input:
        str(REPO / "configs" / "{scene}.yaml"),
    output:
        path=f"{RESULTS}/{{scene}}/path.csv",
        events=f"{RESULTS}/{{scene}}/events.json",
    log:
        f"{RESULTS}/{{scene}}/logs/trace.log",
    benchmark:
        f"{RESULTS}/{{scene}}/benchmarks/trace.tsv"
    resources:
        mem_mb=1000,
        runtime=10,
    shell:
        "rrte trace {input} -o {output.path} --events {output.events} > {log} 2>&1"


rule render_scene:
    input:
        str(REPO / "configs" / "{scene}.yaml"),
    output:
        exr=f"{RESULTS}/{{scene}}/render.exr",
        preview=f"{RESULTS}/{{scene}}/preview.png",
    log:
        f"{RESULTS}/{{scene}}/logs/simulate.log",
    benchmark:
        f"{RESULTS}/{{scene}}/benchmarks/simulate.tsv"
    threads: 2
    resources:
        mem_mb=4000,
        runtime=30,
    shell:
        "NUMBA_NUM_THREADS={threads} rrte simulate {input} -o {output.exr} --preview {output.preview} --quiet > {log} 2>&1"


# ------------------------------------------------------------------ photo series (experiments)
def _photo(wc):
    e = EXPERIMENTS[wc.exp]
    k = int(wc.k)
    if k >= len(e["photos"]):
        raise WorkflowError(f"experiment {wc.exp} has {len(e['photos'])} photos, no photo {k}.")
    return str(Path(e["dir"]) / e["photos"][k])


def _centerlines(wc, folder="centerlines"):
    return [f"{RESULTS}/{wc.exp}/{folder}/photo_{k}.csv" for k in range(len(EXPERIMENTS[wc.exp]["photos"]))]


# what sample and report use: the guided centerlines and their fit, or the first ones
def _used_centerlines(wc):
    return _centerlines(wc, "centerlines_guided" if GUIDED else "centerlines")


USED_FIT = f"{RESULTS}/{{exp}}/fit_guided.json" if GUIDED else f"{RESULTS}/{{exp}}/fit.json"


rule extract:
    input:
        image=_photo,
        config=lambda wc: EXPERIMENTS[wc.exp]["config_path"],
    output:
        csv=f"{RESULTS}/{{exp}}/centerlines/photo_{{k}}.csv",
        sidecar=f"{RESULTS}/{{exp}}/centerlines/photo_{{k}}.json",
        overlay=f"{RESULTS}/{{exp}}/centerlines/photo_{{k}}_overlay.png",
    log:
        f"{RESULTS}/{{exp}}/logs/extract_{{k}}.log",
    benchmark:
        f"{RESULTS}/{{exp}}/benchmarks/extract_{{k}}.tsv"
    resources:
        mem_mb=2000,
        runtime=10,
    shell:
        "rrte extract {input.image} -c {input.config} -o {output.csv} --overlay {output.overlay} > {log} 2>&1"


rule fit:
    input:
        csv=_centerlines,
        config=lambda wc: EXPERIMENTS[wc.exp]["config_path"],
    output:
        f"{RESULTS}/{{exp}}/fit.json",
    log:
        f"{RESULTS}/{{exp}}/logs/fit.log",
    benchmark:
        f"{RESULTS}/{{exp}}/benchmarks/fit.tsv"
    resources:
        mem_mb=2000,
        runtime=60,
    shell:
        "rrte fit {input.csv} -c {input.config} -o {output} > {log} 2>&1"


# the extract <-> fit iteration (`guided: true`): one round, see pipeline/workflow/guided.py
rule extract_guided:
    input:
        image=_photo,
        config=lambda wc: EXPERIMENTS[wc.exp]["config_path"],
        fit=f"{RESULTS}/{{exp}}/fit.json",
    output:
        csv=f"{RESULTS}/{{exp}}/centerlines_guided/photo_{{k}}.csv",
        sidecar=f"{RESULTS}/{{exp}}/centerlines_guided/photo_{{k}}.json",
        overlay=f"{RESULTS}/{{exp}}/centerlines_guided/photo_{{k}}_overlay.png",
    params:
        when=lambda wc: guided_mod.guide_photo_option(EXPERIMENTS[wc.exp]["config_path"], int(wc.k)),
    log:
        f"{RESULTS}/{{exp}}/logs/extract_guided_{{k}}.log",
    benchmark:
        f"{RESULTS}/{{exp}}/benchmarks/extract_guided_{{k}}.tsv"
    resources:
        mem_mb=2000,
        runtime=10,
    shell:
        "rrte extract {input.image} -c {input.config} -o {output.csv} --overlay {output.overlay} "
        "--guide {input.fit} {params.when} > {log} 2>&1"


rule fit_guided:
    input:
        csv=lambda wc: _centerlines(wc, "centerlines_guided"),
        unguided=_centerlines,
        config=lambda wc: EXPERIMENTS[wc.exp]["config_path"],
        fit=f"{RESULTS}/{{exp}}/fit.json",
    output:
        f"{RESULTS}/{{exp}}/fit_guided.json",
    log:
        f"{RESULTS}/{{exp}}/logs/fit_guided.log",
    benchmark:
        f"{RESULTS}/{{exp}}/benchmarks/fit_guided.tsv"
    resources:
        mem_mb=2000,
        runtime=60,
    shell:
        "python -m pipeline.workflow.guided fit {input.csv} --unguided {input.unguided} --first-fit {input.fit} "
        "-c {input.config} -o {output} > {log} 2>&1"


# The emcee backend lives at <folder>/chain/posterior.h5, which is NOT a declared output:
# Snakemake deletes the outputs of an interrupted job before rerunning it, which would throw the
# chain away. A rerun continues that chain; when sampling ends rrte sample moves it onto the output
# (--move-to), and the summary names it there.
# rrte sample exits 1 when the max_steps cap (not convergence) ended the chain; the summary then
# exists and says so ("cap_hit"), which the default run accepts; any other failure fails the job.
SAMPLE_SHELL = (
    "mkdir -p {params.chain_dir} && rc=0 && "
    "NUMBA_NUM_THREADS=1 rrte sample {input.csv} -c {input.config} --fit {input.fit} -o {params.chain} "
    "--summary {output.summary} --move-to {output.posterior} --workers {threads} --no-progress {params.cap} "
    "> {log} 2>&1 || rc=$?; "
    "if [ $rc -ne 0 ] && ! {{ [ $rc -eq 1 ] && [ -s {output.summary} ]; }}; then exit $rc; fi"
)


def _cap():
    return f"--max-steps {SAMPLE['max_steps']}" if SAMPLE.get("max_steps") else ""


rule sample:
    input:
        csv=_used_centerlines,
        config=lambda wc: EXPERIMENTS[wc.exp]["config_path"],
        fit=USED_FIT,
    output:
        posterior=f"{RESULTS}/{{exp}}/posterior.h5",
        summary=f"{RESULTS}/{{exp}}/posterior.json",
    params:
        chain_dir=f"{RESULTS}/{{exp}}/chain",
        chain=f"{RESULTS}/{{exp}}/chain/posterior.h5",
        cap=_cap(),
    log:
        f"{RESULTS}/{{exp}}/logs/sample.log",
    benchmark:
        f"{RESULTS}/{{exp}}/benchmarks/sample.tsv"
    threads: SAMPLE["threads"]
    resources:
        mem_mb=4000,
        runtime=120,
    shell:
        SAMPLE_SHELL


rule report:
    input:
        images=lambda wc: [str(Path(EXPERIMENTS[wc.exp]["dir"]) / p) for p in EXPERIMENTS[wc.exp]["photos"]],
        csv=_used_centerlines,
        config=lambda wc: EXPERIMENTS[wc.exp]["config_path"],
        fit=USED_FIT,
        posterior=f"{RESULTS}/{{exp}}/posterior.h5",
        summary=f"{RESULTS}/{{exp}}/posterior.json",
    output:
        report(f"{RESULTS}/{{exp}}/report.html", category="Beam-fit reports", labels={"experiment": "{exp}"}),
    params:
        truth=lambda wc: f"--truth {EXPERIMENTS[wc.exp]['truth_path']}" if EXPERIMENTS[wc.exp]["truth_path"] else "",
        extra=config["report_options"],
    log:
        f"{RESULTS}/{{exp}}/logs/report.log",
    benchmark:
        f"{RESULTS}/{{exp}}/benchmarks/report.tsv"
    threads: 2
    resources:
        mem_mb=4000,
        runtime=30,
    shell:
        "NUMBA_NUM_THREADS={threads} rrte report -c {input.config} --images {input.images} --centerlines {input.csv} "
        "--fit {input.fit} --posterior {input.posterior} --summary {input.summary} {params.truth} "
        "-o {output} {params.extra} > {log} 2>&1"


# ------------------------------------------------------------------ parameter sweeps
SW = f"{RESULTS}/sweeps/{{sweep}}/{{point}}"


rule sweep_config:
    input:
        sweep=lambda wc: str(SWEEPS[wc.sweep].path),
        base=lambda wc: str(SWEEPS[wc.sweep].base_path),
    output:
        f"{SW}/config.yaml",
    log:
        f"{SW}/logs/config.log",
    resources:
        mem_mb=500,
        runtime=5,
    shell:
        "python -m pipeline.workflow.sweep config {input.sweep} {wildcards.point} -o {output} > {log} 2>&1"


rule sweep_simulate:
    input:
        f"{SW}/config.yaml",
    output:
        exr=f"{SW}/render.exr",
        photo=f"{SW}/photo.jpg",
    log:
        f"{SW}/logs/simulate.log",
    benchmark:
        f"{SW}/benchmarks/simulate.tsv"
    resources:
        mem_mb=2000,
        runtime=20,
    shell:
        "NUMBA_NUM_THREADS={threads} rrte simulate {input} -o {output.exr} --photo {output.photo} --quiet > {log} 2>&1"


rule sweep_extract:
    input:
        image=lambda wc: f"{RESULTS}/sweeps/{wc.sweep}/{wc.point}/" + ("photo.jpg" if SWEEPS[wc.sweep].image == "photo" else "render.exr"),
        config=f"{SW}/config.yaml",
    output:
        csv=f"{SW}/centerline.csv",
        sidecar=f"{SW}/centerline.json",
    log:
        f"{SW}/logs/extract.log",
    benchmark:
        f"{SW}/benchmarks/extract.tsv"
    resources:
        mem_mb=2000,
        runtime=10,
    shell:
        "rrte extract {input.image} -c {input.config} -o {output.csv} > {log} 2>&1"


rule sweep_fit:
    input:
        csv=f"{SW}/centerline.csv",
        config=f"{SW}/config.yaml",
    output:
        f"{SW}/fit.json",
    log:
        f"{SW}/logs/fit.log",
    benchmark:
        f"{SW}/benchmarks/fit.tsv"
    resources:
        mem_mb=2000,
        runtime=60,
    shell:
        "rrte fit {input.csv} -c {input.config} -o {output} > {log} 2>&1"


rule sweep_extract_guided:
    input:
        image=lambda wc: f"{RESULTS}/sweeps/{wc.sweep}/{wc.point}/" + ("photo.jpg" if SWEEPS[wc.sweep].image == "photo" else "render.exr"),
        config=f"{SW}/config.yaml",
        fit=f"{SW}/fit.json",
    output:
        csv=f"{SW}/centerline_guided.csv",
        sidecar=f"{SW}/centerline_guided.json",
    log:
        f"{SW}/logs/extract_guided.log",
    benchmark:
        f"{SW}/benchmarks/extract_guided.tsv"
    resources:
        mem_mb=2000,
        runtime=10,
    shell:
        "rrte extract {input.image} -c {input.config} -o {output.csv} --guide {input.fit} > {log} 2>&1"


use rule fit_guided as sweep_fit_guided with:
    input:
        csv=f"{SW}/centerline_guided.csv",
        unguided=f"{SW}/centerline.csv",
        config=f"{SW}/config.yaml",
        fit=f"{SW}/fit.json",
    output:
        f"{SW}/fit_guided.json",
    log:
        f"{SW}/logs/fit_guided.log",
    benchmark:
        f"{SW}/benchmarks/fit_guided.tsv"


use rule sample as sweep_sample with:
    input:
        csv=f"{SW}/centerline_guided.csv" if GUIDED else f"{SW}/centerline.csv",
        config=f"{SW}/config.yaml",
        fit=f"{SW}/fit_guided.json" if GUIDED else f"{SW}/fit.json",
    output:
        posterior=f"{SW}/posterior.h5",
        summary=f"{SW}/posterior.json",
    params:
        chain_dir=f"{SW}/chain",
        chain=f"{SW}/chain/posterior.h5",
        cap="",
    log:
        f"{SW}/logs/sample.log",
    benchmark:
        f"{SW}/benchmarks/sample.tsv"
    threads: 1


def _sweep_point_outputs(wc):
    sw = SWEEPS[wc.sweep]
    last = ["posterior.json" if sw.stages == "sample" else sweepmod.fit_file(sw)]
    if sw.guided:  # the summary puts the first fit beside the guided one
        last.append("fit.json")
    return [f"{RESULTS}/sweeps/{wc.sweep}/{p}/{f}" for p in sw.points for f in last]


rule sweep_summary:
    input:
        _sweep_point_outputs,
    output:
        csv=f"{RESULTS}/sweeps/{{sweep}}/summary.csv",
        html=report(f"{RESULTS}/sweeps/{{sweep}}/report.html", category="Sweeps", labels={"sweep": "{sweep}"}),
    params:
        sweep=lambda wc: str(SWEEPS[wc.sweep].path),
        results=f"{RESULTS}/sweeps/{{sweep}}",
        guided="--guided" if GUIDED else "",
    log:
        f"{RESULTS}/sweeps/{{sweep}}/logs/summary.log",
    resources:
        mem_mb=1000,
        runtime=10,
    shell:
        "python -m pipeline.workflow.sweep summarise {params.sweep} --results {params.results} --csv {output.csv} --html {output.html} {params.guided} > {log} 2>&1"


def _summarise_after_failure():
    # --keep-going: the failed points block the summary rule; write it anyway, marking them.
    for name, sw in SWEEPS.items():
        d = Path(RESULTS) / "sweeps" / name
        if d.is_dir():
            try:
                c, h = sweepmod.summarise(sw, d)
                # back-dated (2000-01-01; Snakemake ignores an mtime of 0), so the next run sees it
                # out of date and retries the failed points before rewriting it
                for f in (c, h):
                    os.utime(f, (946684800, 946684800))
                print(f"sweep {name}: summary with failed points marked -> {c}, {h}")
            except Exception as exc:  # the run has failed already; say why the summary could not be written
                print(f"sweep {name}: could not write the summary ({exc.__class__.__name__}: {exc})")


onerror:
    _summarise_after_failure()


# ------------------------------------------------------------------ data_synthetic (regenerate)
# These rules have no file inputs on purpose: on a fresh clone the committed files must not look
# out of date (checkout mtimes are arbitrary), so the default run never re-renders them. The
# renders (EXR, the truth's source) go to results/, only the JPEG photos are committed.
SYN_RES = f"{RESULTS}/synthetic/{{series}}"


def _synthetic_files(n):
    d = SYN / n
    out = [d / f"photo_{k}.jpg" for k in range(N_SYN_PHOTOS)] + [d / "truth.json", d / "experiment.yaml"]
    out += [d / "calibration" / f"view_{i}.jpg" for i in range(N_SYN_VIEWS)] + [d / "calibration" / "camera.yaml"]
    return [str(p) for p in out]


rule synthetic:
    input:
        [f for n in SYN_SERIES for f in _synthetic_files(n)],


rule synthetic_setup:
    output:
        experiment=f"{SYN}/{{series}}/experiment.yaml",
        truth=f"{SYN}/{{series}}/truth.json",
        photos=expand(f"{SYN}/{{{{series}}}}/photo_{{k}}.yaml", k=range(N_SYN_PHOTOS)),
    log:
        f"{SYN_RES}/logs/setup.log",
    shell:
        f"python -m pipeline.workflow.synthetic setup {SYN}/{{wildcards.series}} > {{log}} 2>&1"


rule synthetic_photo:
    input:
        ancient(f"{SYN}/{{series}}/photo_{{k}}.yaml"),
    output:
        photo=f"{SYN}/{{series}}/photo_{{k}}.jpg",
        exr=f"{SYN_RES}/render_{{k}}.exr",
    log:
        f"{SYN_RES}/logs/photo_{{k}}.log",
    benchmark:
        f"{SYN_RES}/benchmarks/photo_{{k}}.tsv"
    threads: 2
    shell:
        "NUMBA_NUM_THREADS={threads} rrte simulate {input} -o {output.exr} --photo {output.photo} --quiet > {log} 2>&1"


rule synthetic_charuco:
    output:
        expand(f"{SYN}/{{{{series}}}}/calibration/view_{{i}}.jpg", i=range(N_SYN_VIEWS)),
    log:
        f"{SYN_RES}/logs/charuco.log",
    shell:
        f"python -m pipeline.workflow.synthetic charuco {SYN}/{{wildcards.series}} > {{log}} 2>&1"


# what an experimenter does with the views: rrte calibrate (the board and distortion model from
# the experiment's calibration section)
rule synthetic_calibrate:
    input:
        views=ancient(expand(f"{SYN}/{{{{series}}}}/calibration/view_{{i}}.jpg", i=range(N_SYN_VIEWS))),
        config=ancient(f"{SYN}/{{series}}/experiment.yaml"),
    output:
        f"{SYN}/{{series}}/calibration/camera.yaml",
    log:
        f"{SYN_RES}/logs/calibrate.log",
    shell:
        "rrte calibrate {input.views} -c {input.config} -o {output} > {log} 2>&1"

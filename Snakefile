# rrte workflow: every stage is an `rrte` subcommand; rules stay small, logic lives in pipeline/.
# Run: snakemake --cores 2   (see README.md). Scales out through Snakemake executor plugins.
from snakemake.utils import validate

from pipeline.config import read_yaml, SCHEMA_PATH

configfile: "configs/workflow.yaml"
validate(config, "configs/workflow.schema.json")

RESULTS = config["results"]
EXPERIMENTS = config["experiments"]

# Validate every scene config against the one schema the CLI uses, before any job starts.
for _exp in EXPERIMENTS:
    _data, _ = read_yaml(f"configs/{_exp}.yaml")
    validate(_data, str(SCHEMA_PATH))


rule all:
    input:
        expand(f"{RESULTS}/{{exp}}/path.csv", exp=EXPERIMENTS),


rule trace:
    input:
        "configs/{exp}.yaml",
    output:
        path=f"{RESULTS}/{{exp}}/path.csv",
        events=f"{RESULTS}/{{exp}}/events.json",
    log:
        f"{RESULTS}/{{exp}}/logs/trace.log",
    benchmark:
        f"{RESULTS}/{{exp}}/benchmarks/trace.tsv"
    shell:
        "rrte trace {input} -o {output.path} --events {output.events} > {log} 2>&1"

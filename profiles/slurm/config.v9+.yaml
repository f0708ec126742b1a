# SLURM through snakemake-executor-plugin-slurm (pip install snakemake-executor-plugin-slurm).
#   snakemake --profile profiles/slurm --config sweeps='[d_three]'
# Keys are Snakemake's long command-line options (Snakemake >= 8 profile syntax; this file name
# is picked by Snakemake >= 9). Replace the account and partition with your cluster's.
executor: slurm
jobs: 200                  # jobs queued or running at once
latency-wait: 60           # shared file systems can show a finished job's outputs late
rerun-incomplete: true     # a killed job is redone; the emcee chain itself is continued
keep-going: true           # one bad sweep point fails, the others finish; the summary marks it
restart-times: 1
printshellcmds: true
default-resources:
  slurm_account: "MY_ACCOUNT"
  slurm_partition: "MY_PARTITION"
  runtime: 30              # minutes
  mem_mb: 2000
set-threads:
  render_scene: 4
  sample: 8                # emcee walkers across processes (rrte sample --workers {threads})
  report: 2
set-resources:
  render_scene:
    mem_mb: 8000
    runtime: 60
  sample:
    mem_mb: 4000
    runtime: 240
  sweep_sample:
    runtime: 240
  fit:
    runtime: 120
  sweep_fit:
    runtime: 60
  synthetic_photo:
    mem_mb: 8000

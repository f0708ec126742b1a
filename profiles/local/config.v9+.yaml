# This machine: snakemake --profile profiles/local
cores: 2
rerun-incomplete: true     # redo a job killed mid-way (the emcee chain continues from its backend)
keep-going: true           # a failed sweep point does not stop the others
printshellcmds: true
default-resources:
  mem_mb: 2000

# What `snakemake --cores 2` runs. Each experiment is a scene config in configs/<name>.yaml,
# validated against configs/schema.json at start-up.
experiments:
  - bouncing_330
  - bouncing_258
  - bending

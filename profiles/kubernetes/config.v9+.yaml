# Kubernetes through snakemake-executor-plugin-kubernetes, with the files in S3 through
# snakemake-storage-plugin-s3 (pods share no file system; every input and output is staged
# through the bucket, so each job is independent and file-based).
#
#   pip install snakemake-executor-plugin-kubernetes snakemake-storage-plugin-s3
#   export AWS_ACCESS_KEY_ID=... AWS_SECRET_ACCESS_KEY=...   # passed to the pods as a secret
#   snakemake --profile profiles/kubernetes --config sweeps='[d_three]'
#
# The image must hold this package and its dependencies, e.g. built from the repository with
#   FROM python:3.11-slim ; COPY . /rrte ; RUN pip install /rrte
# (the Snakefile and the configs are shipped to each pod by Snakemake itself).
executor: kubernetes
container-image: "ghcr.io/YOUR_ORG/rrte:0.1.0"
kubernetes-namespace: "default"
kubernetes-cpu-scalar: 0.95        # Kubernetes keeps part of each node's CPUs for itself
# kubernetes-service-account-name: "rrte"      # e.g. for workload identity
default-storage-provider: s3
default-storage-prefix: "s3://YOUR_BUCKET/rrte"
storage-s3-endpoint-url: "https://s3.amazonaws.com"   # or a MinIO endpoint
envvars:
  - AWS_ACCESS_KEY_ID
  - AWS_SECRET_ACCESS_KEY
jobs: 100
latency-wait: 10
rerun-incomplete: true
keep-going: true
default-resources:
  mem_mb: 2000
  disk_mb: 4000
  runtime: 30
set-threads:
  render_scene: 4
  sample: 8
set-resources:
  render_scene:
    mem_mb: 8000
  sample:
    mem_mb: 4000

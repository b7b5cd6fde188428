#!/usr/bin/env bash
# Workers as a Slurm job array on spare nodes: sbatch --array=0-31 deploy/slurm/worker.sbatch
# Slurm sends SIGTERM before the time limit (--signal); the worker drains and gives back unfinished jobs.
#SBATCH --job-name=cacti-worker
#SBATCH --cpus-per-task=16
#SBATCH --mem=16G
#SBATCH --time=08:00:00
#SBATCH --signal=TERM@120
#SBATCH --requeue
set -euo pipefail
: "${CACTI_COORDINATOR:?set CACTI_COORDINATOR=http://head:7070}"
exec "${CACTI_WORKER_BIN:-worker}" --coordinator "$CACTI_COORDINATOR" --slots "${SLURM_CPUS_PER_TASK:-16}" \
  --name "slurm-${SLURM_ARRAY_JOB_ID:-0}-${SLURM_ARRAY_TASK_ID:-0}" --cache-dir "${TMPDIR:-/tmp}/cacti-cache" --drain-timeout-s 90

#!/usr/bin/env bash
#SBATCH --job-name=sweep
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=32
#SBATCH --cpus-per-task=1
#SBATCH --time=12:00:00
#SBATCH --output=sweep-%j.out
# Usage: sbatch [--nodes N --time HH:MM:SS] sweep-allocation.sbatch SPEC [STORE-TO-RESUME]
# SPEC's store may be a shared-file-system path or an object store URL (s3://...; AWS_* in the environment).
set -euo pipefail
SPEC=${1:?usage: sbatch sweep-allocation.sbatch SPEC}
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1
SCHEDFILE=${SLURM_SUBMIT_DIR:-.}/scheduler-${SLURM_JOB_ID:-local}.json
# workers retire 10 minutes before the walltime, staggered, instead of being killed mid-unit
WALL_MIN=$(squeue -j "${SLURM_JOB_ID}" -h -o %L 2>/dev/null | awk -F'[-:]' '{ if (NF==4) print $1*1440+$2*60+$3; else if (NF==3) print $1*60+$2; else print $1 }')
LIFETIME=$(( ${WALL_MIN:-720} - 10 ))m

dask scheduler --scheduler-file "$SCHEDFILE" --dashboard-address :8787 &
while [ ! -s "$SCHEDFILE" ]; do sleep 1; done
srun --ntasks="$SLURM_NTASKS" --cpus-per-task=1 \
    dask worker --scheduler-file "$SCHEDFILE" --nthreads 1 --memory-limit 0 \
        --lifetime "$LIFETIME" --lifetime-stagger 2m &
ADDRESS=$(python -c "import json,sys; print(json.load(open(sys.argv[1]))['address'])" "$SCHEDFILE")
# A resubmitted allocation runs on other nodes: the lock left by the ended job names another host and is
# refused unless SWEEP_BREAK_LOCK=1 (sbatch --export=ALL,SWEEP_BREAK_LOCK=1 ...) says that job is over.
BREAK=${SWEEP_BREAK_LOCK:+--break-lock}
if [ -n "${2:-}" ]; then
    sweep resume "$2" --scheduler "$ADDRESS" $BREAK
else
    sweep run "$SPEC" --scheduler "$ADDRESS" $BREAK
fi

# The same configuration as a dask config file: copy to ~/.config/dask/jobqueue.yaml
jobqueue:
  slurm:
    name: sweep-worker
    queue: normal
    account: myproject
    cores: 32
    processes: 32
    memory: 64GB
    walltime: "12:00:00"
    worker-extra-args: ["--nthreads", "1", "--lifetime", "11h50m", "--lifetime-stagger", "4m"]
    job-script-prologue:
      - export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1
      - source .venv/bin/activate
    log-directory: sweep-logs

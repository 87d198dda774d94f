# sweep run spec.toml --cluster deploy/slurm/cluster.yaml
kind: slurm            # dask_jobqueue.SLURMCluster
jobs: 4                # cluster.scale(jobs=4); or use `adapt` below
# adapt: {minimum_jobs: 1, maximum_jobs: 20}
options:               # keyword arguments of SLURMCluster
  queue: normal
  account: myproject
  cores: 32            # cores per job
  processes: 32        # one worker process per core ...
  memory: 64GB
  walltime: "12:00:00"
  job_name: sweep-worker
  interface: null
  worker_extra_args: ["--nthreads", "1", "--lifetime", "11h50m", "--lifetime-stagger", "4m"]
  job_script_prologue:
    - export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1
    - source .venv/bin/activate
  log_directory: sweep-logs

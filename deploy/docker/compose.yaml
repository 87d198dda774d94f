# docker compose -f deploy/docker/compose.yaml up --scale worker=4
# The spec is read from ./specs (mounted at /specs), the atlas is written to the shared volume /atlas.
services:
  scheduler:
    image: sweep:0.1.0
    build: {context: ../.., dockerfile: deploy/docker/Dockerfile}
    command: ["dask", "scheduler", "--port", "8786", "--dashboard-address", ":8787"]
    ports:
      - "127.0.0.1:8786:8786"
      - "127.0.0.1:8787:8787"
  worker:
    image: sweep:0.1.0
    command: ["dask", "worker", "tcp://scheduler:8786", "--nthreads", "1", "--memory-limit", "0"]
    environment: {OMP_NUM_THREADS: "1", OPENBLAS_NUM_THREADS: "1", MKL_NUM_THREADS: "1"}
    volumes: ["atlas:/atlas"]
    depends_on: [scheduler]
  driver:
    image: sweep:0.1.0
    command: ["sweep", "run", "/specs/spec.toml", "--scheduler", "tcp://scheduler:8786"]
    volumes: ["atlas:/atlas", "./specs:/specs:ro"]
    depends_on: [scheduler, worker]
volumes:
  atlas: {}

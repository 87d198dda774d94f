# One image for the driver (sweep), the scheduler (dask scheduler) and the workers (dask worker),
# with s3fs for atlases in object storage (store = "s3://bucket/atlas.zarr"; AWS_* in the environment).
# Build from the repository root:  docker build -f deploy/docker/Dockerfile -t sweep:0.1.0 .
FROM python:3.11-slim
ENV OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 PYTHONUNBUFFERED=1
WORKDIR /src
COPY pyproject.toml README.md ./
COPY sweep ./sweep
COPY workers ./workers
RUN pip install --no-cache-dir .[s3] && useradd --create-home sweep
USER sweep
WORKDIR /atlas
CMD ["sweep", "--help"]

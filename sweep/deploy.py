"""Clusters from a deploy config file (``sweep run --cluster CONFIG``).

A config is YAML (or TOML) with ``kind`` (slurm, pbs, sge, lsf, htcondor, oar, moab: dask-jobqueue;
``local``: a LocalCluster), ``options`` (keyword arguments of the cluster class), and either ``jobs`` /
``workers`` (a fixed scale) or ``adapt`` (keyword arguments of ``cluster.adapt``). Examples are in
``deploy/``. Building a jobqueue cluster object starts only a local scheduler; jobs are submitted
when it is scaled, so ``job_script`` works offline.

:func:`load_tls_config` reads a dask TLS config file (the layout of ``deploy/tls/dask-tls.yaml``) for
``sweep run --scheduler tls://... --tls-config FILE``.
"""

from __future__ import annotations

import os
import tomllib
from pathlib import Path
from typing import Any

from sweep.errors import ClusterError, InputError

__all__ = ["JOBQUEUE_KINDS", "load_cluster_config", "build_cluster", "job_script", "start_cluster",
           "load_tls_config"]

JOBQUEUE_KINDS = {
    "slurm": "SLURMCluster",
    "pbs": "PBSCluster",
    "sge": "SGECluster",
    "lsf": "LSFCluster",
    "htcondor": "HTCondorCluster",
    "oar": "OARCluster",
    "moab": "MoabCluster",
}
KINDS = (*JOBQUEUE_KINDS, "local")
KEYS = {"kind", "options", "jobs", "workers", "adapt"}


def load_cluster_config(path: str | os.PathLike) -> dict[str, Any]:
    """Read and check a cluster config; InputError naming the field otherwise."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"`--cluster` must name a config file (no file {os.fspath(p)!r}).")
    text = p.read_text()
    try:
        if p.suffix == ".toml":
            cfg = tomllib.loads(text)
        else:
            import yaml

            cfg = yaml.safe_load(text)
    except Exception as exc:
        raise InputError(f"`--cluster` {os.fspath(p)!r} does not parse: {str(exc).splitlines()[0]}") from None
    if not isinstance(cfg, dict):
        raise InputError(f"`--cluster` {os.fspath(p)!r} must hold a mapping with `kind` and `options`.")
    unknown = set(cfg) - KEYS
    if unknown:
        raise InputError(f"cluster config: unknown key(s) {sorted(unknown)}; allowed: {sorted(KEYS)}.")
    kind = cfg.get("kind")
    if kind not in KINDS:
        raise InputError(f"cluster config: `kind` must be one of {', '.join(KINDS)} (got {kind!r}).")
    options = cfg.get("options") or {}
    if not isinstance(options, dict):
        raise InputError("cluster config: `options` must be a mapping of keyword arguments.")
    for key in ("jobs", "workers"):
        if key in cfg and (not isinstance(cfg[key], int) or cfg[key] < 1):
            raise InputError(f"cluster config: `{key}` must be a positive integer (got {cfg[key]!r}).")
    if "adapt" in cfg and not isinstance(cfg["adapt"], dict):
        raise InputError("cluster config: `adapt` must be a mapping (e.g. {minimum_jobs: 1, maximum_jobs: 20}).")
    return {"kind": kind, "options": options, **{k: cfg[k] for k in ("jobs", "workers", "adapt") if k in cfg}}


def build_cluster(cfg: dict[str, Any]):
    """The cluster object of a config (not yet scaled)."""
    kind, options = cfg["kind"], dict(cfg["options"])
    if kind == "local":
        from distributed import LocalCluster

        options.setdefault("threads_per_worker", 1)
        options.setdefault("processes", True)
        options.setdefault("n_workers", 0)
        return LocalCluster(**options)
    try:
        import dask_jobqueue
    except ImportError:
        raise ClusterError(f"`kind = {kind}` needs dask-jobqueue: pip install dask-jobqueue") from None
    cls = getattr(dask_jobqueue, JOBQUEUE_KINDS[kind])
    try:
        return cls(**options)
    except TypeError as exc:
        raise InputError(f"cluster config: bad `options` for {cls.__name__}: {exc}") from None


def job_script(cfg: dict[str, Any]) -> str:
    """The batch script a jobqueue config would submit (offline: nothing is submitted)."""
    if cfg["kind"] not in JOBQUEUE_KINDS:
        raise InputError(f"cluster config: `kind = {cfg['kind']}` has no batch script")
    cluster = build_cluster(cfg)
    try:
        return cluster.job_script()
    finally:
        cluster.close()


def start_cluster(cfg: dict[str, Any]):
    """Build and scale the cluster of a config; returns it (the caller makes a Client and closes both)."""
    cluster = build_cluster(cfg)
    try:
        if "adapt" in cfg:
            cluster.adapt(**cfg["adapt"])
        elif "jobs" in cfg:
            cluster.scale(jobs=cfg["jobs"])
        elif "workers" in cfg:
            cluster.scale(cfg["workers"])
        else:
            cluster.scale(jobs=1) if cfg["kind"] in JOBQUEUE_KINDS else cluster.scale(os.cpu_count() or 1)
    except Exception as exc:
        cluster.close()
        raise ClusterError(f"could not scale the {cfg['kind']} cluster: {exc}") from exc
    return cluster


TLS_FILE_KEYS = ("ca-file", "cert", "key")


def load_tls_config(path: str | os.PathLike) -> dict[str, Any]:
    """The ``distributed.comm`` keys of a dask TLS config file, dotted, for ``dask.config.set``.

    Relative certificate paths are taken relative to the folder of the file (so that
    ``--tls-config deploy/tls/dask-tls.yaml`` works from anywhere); missing files are an InputError.
    """
    import yaml

    p = Path(path)
    if not p.is_file():
        raise InputError(f"`--tls-config` must name a dask config file (no file {os.fspath(p)!r}).")
    try:
        cfg = yaml.safe_load(p.read_text())
    except yaml.YAMLError as exc:
        raise InputError(f"`--tls-config` {os.fspath(p)!r} does not parse: {str(exc).splitlines()[0]}") from None
    comm = (cfg or {}).get("distributed", {}).get("comm") if isinstance(cfg, dict) else None
    if not isinstance(comm, dict) or not isinstance(comm.get("tls"), dict):
        raise InputError(f"`--tls-config` {os.fspath(p)!r} has no `distributed.comm.tls` section "
                         f"(see deploy/tls/dask-tls.yaml).")
    out: dict[str, Any] = {}

    def walk(prefix: str, node: Any) -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                walk(f"{prefix}.{k}", v)
            return
        if prefix.rsplit(".", 1)[-1] in TLS_FILE_KEYS and isinstance(node, str):
            f = Path(node).expanduser()
            f = f if f.is_absolute() else (p.parent / f)
            if not f.is_file():
                raise InputError(f"`--tls-config` {os.fspath(p)!r}: `{prefix.removeprefix('distributed.comm.')}` "
                                 f"names no file ({os.fspath(f)!r}).")
            node = os.fspath(f.resolve())
        out[prefix] = node

    walk("distributed.comm", comm)
    return out

"""The service settings: where the state lives, the limits and caps, the timeouts."""

from __future__ import annotations

import ipaddress
import os
from dataclasses import dataclass
from pathlib import Path

from sweep.errors import InputError

__all__ = ["ServiceConfig", "NETWORK_FILESYSTEMS", "filesystem_type", "check_local", "is_loopback"]

# file systems on which SQLite's locking and fsync cannot be trusted
NETWORK_FILESYSTEMS = {"nfs", "nfs4", "cifs", "smb3", "smbfs", "lustre", "gpfs", "beegfs", "ceph", "glusterfs",
                       "fuse.sshfs", "fuse.glusterfs", "afs", "9p", "fuse.s3fs", "fuse.gcsfuse", "wekafs", "panfs"}


@dataclass(frozen=True)
class ServiceConfig:
    state_dir: Path
    host: str = "127.0.0.1"
    port: int = 8750
    scheduler: str | None = None  # a dask scheduler address; None: an embedded cluster (sweep.service.cluster)
    workers: int | None = None  # workers of the embedded cluster (default: one per core)
    max_running: int = 2  # campaigns running at once, all users (0 holds the queue)
    user_max_queued: int = 10  # queued campaigns per user
    user_max_running: int = 1  # running campaigns per user
    max_body_bytes: int = 256 * 1024  # a submitted spec
    max_points: int = 10_000_000  # grid points of one campaign
    max_cells: int = 5_000  # lattice cells of one campaign
    cancel_timeout: float = 60.0  # seconds the units in flight of a cancelled campaign may take
    retry_after: int = 30  # seconds, in the Retry-After of a 429
    heartbeat: float = 2.0  # seconds between scheduler heartbeats
    worker_nice: int = 10  # niceness of the embedded cluster's workers (they share the cores with the API)
    # per-request and per-user bounds of the API (docs/service.md, "Limits")
    max_units: int = 100_000  # units of one campaign (each unit is one task and one chunk file per variable)
    max_chunk_files: int = 1_000_000  # chunk files of one campaign's atlas (units x variables)
    user_max_streams: int = 8  # open event streams (SSE) per user
    user_max_polls: int = 16  # long polls (`GET /campaigns/{id}?wait=`) waiting at once per user
    stream_max_seconds: float = 1800.0  # an event stream is closed after this long (the client reconnects)
    page_max_bytes: int = 1_000_000  # a page of `GET /campaigns` (and of events) stops at about this size
    cache_max_bytes: int = 32_000_000  # the serialized campaigns and summaries kept in memory
    # requests a second per user (per client address without a valid token), sustained, and at once on a
    # full bucket (sweep.service.ratelimit): over it, 429 with Retry-After before any route
    rate_limit: float = 100.0
    rate_burst: int = 500
    # the front door (sweep.service.guard): a request head must arrive within header_timeout seconds and fit
    # in max_header_bytes; past max_connections (TLS handshakes in progress included) the connection that has
    # waited longest for a head or for the end of its handshake is closed
    header_timeout: float = 20.0
    body_timeout: float = 30.0  # a request body must arrive whole within this (256 kB: at least ~9 kB/s)
    handshake_timeout: float = 10.0  # a TLS handshake (--tls-cert) must end within this
    keep_alive_timeout: int = 5  # seconds an idle keep-alive connection stays open after a response
    max_header_bytes: int = 32 * 1024
    max_request_line: int = 8 * 1024
    max_connections: int = 512
    tls_cert: Path | None = None  # serve HTTPS with this certificate (PEM) and key
    tls_key: Path | None = None
    log_max_bytes: int = 10 * 1024 * 1024  # service.log rotates at this size (5 old files kept)
    behind_tls_proxy: bool = False  # a non-loopback bind without tls_cert: a TLS-terminating proxy is in front

    @property
    def db_path(self) -> Path:
        return self.state_dir / "sweep-service.sqlite"

    atlas_root: Path | None = None  # where the atlases go (default <state>/atlases); shared with remote workers

    @property
    def atlas_dir(self) -> Path:
        return self.atlas_root or self.state_dir / "atlases"

    @property
    def log_path(self) -> Path:
        return self.state_dir / "service.log"


def filesystem_type(path: Path) -> str | None:
    """The type of the file system holding ``path`` (from /proc/mounts; None where unknown)."""
    try:
        mounts = Path("/proc/mounts").read_text().splitlines()
    except OSError:
        return None
    target = os.path.realpath(path)
    best, fstype = "", None
    for line in mounts:
        parts = line.split()
        if len(parts) < 3:
            continue
        mount = parts[1].replace("\\040", " ")
        if (target == mount or target.startswith(mount.rstrip("/") + "/")) and len(mount) >= len(best):
            best, fstype = mount, parts[2]
    return fstype


def check_local(path: Path) -> None:
    """Refuse a state directory on a network file system (SQLite locking and fsync are unreliable there)."""
    fstype = filesystem_type(path)
    if fstype is not None and fstype.lower() in NETWORK_FILESYSTEMS:
        raise InputError(f"`--state`: {os.fspath(path)!r} is on a network file system ({fstype}); the service "
                         f"state (SQLite) must be on a local disk")


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False

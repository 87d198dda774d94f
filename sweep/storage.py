"""Where an atlas lives: a plain local path, or an fsspec URL such as ``s3://bucket/atlas.zarr``.

A local store is opened by plain path (zarr's ``LocalStore`` writes every chunk to a ``*.partial`` file
and renames it: a killed writer never leaves a torn chunk); a ``file://`` URL is turned into a plain path.
Any other URL goes through fsspec (zarr's ``FsspecStore`` for the arrays, the same filesystem for the
lock, the progress file and the scans). An object store has no partial files (a PUT is atomic) and
no rename; the lock there is an object that is written, then read back (see :class:`sweep.store.StoreLock`).

Credentials, endpoint and region come from the standard environment of every process (driver and
workers): for S3 ``AWS_ACCESS_KEY_ID``, ``AWS_SECRET_ACCESS_KEY``, ``AWS_ENDPOINT_URL`` (or
``AWS_ENDPOINT_URL_S3``), ``AWS_DEFAULT_REGION``, ``AWS_PROFILE`` and ``~/.aws``, as botocore reads them.
Nothing of it is ever written into the atlas.
"""

from __future__ import annotations

import contextlib
import os
import uuid
from pathlib import Path

from sweep.errors import InputError, StoreError

__all__ = ["Location", "location", "is_url", "PROTOCOL_PACKAGES"]

# the package fsspec needs for a protocol (named in the message when it is missing)
PROTOCOL_PACKAGES = {"s3": "s3fs", "s3a": "s3fs", "gs": "gcsfs", "gcs": "gcsfs", "az": "adlfs", "abfs": "adlfs",
                     "abfss": "adlfs"}


def is_url(store: str | os.PathLike) -> bool:
    """True for an fsspec URL other than ``file://`` (which is a plain local path)."""
    s = os.fspath(store)
    return "://" in s and not s.startswith("file://")


class Location:
    """An atlas store: ``path`` (a :class:`~pathlib.Path`) when local, ``fs`` and ``root`` when a URL."""

    def __init__(self, store: str | os.PathLike):
        s = os.fspath(store)
        if s.startswith("file://"):
            s = s[len("file://"):]
        self.remote = is_url(s)
        self.path: Path | None = None
        self.protocol = "file"
        if not self.remote:
            self.path = Path(s)
            self.url = s
            return
        self.url = s.rstrip("/")
        self.protocol = protocol = self.url.split("://", 1)[0]
        try:
            import fsspec

            self.fs, self.root = fsspec.core.url_to_fs(self.url)
        except ImportError:
            pkg = PROTOCOL_PACKAGES.get(protocol, f"the fsspec implementation of {protocol}://")
            extra = " (or `pip install 'sweep[s3]'`)" if pkg == "s3fs" else ""
            raise StoreError(f"store {self.url!r}: {protocol}:// stores need {pkg}: pip install {pkg}{extra}") from None
        except ValueError as exc:
            raise InputError(f"`run.store` {self.url!r}: {str(exc).splitlines()[0]}") from None
        self.root = self.root.rstrip("/")

    def __str__(self) -> str:
        return self.url

    def __repr__(self) -> str:
        return f"Location({self.url!r})"

    @property
    def name(self) -> str:
        return self.url.rstrip("/").rsplit("/", 1)[-1]

    # ---- what zarr and xarray open
    def zarr_store(self, read_only: bool = False):
        """A plain path string (local: atomic writes) or a zarr ``FsspecStore``."""
        if not self.remote:
            return os.fspath(self.path)
        from zarr.storage import FsspecStore

        return FsspecStore.from_url(self.url, read_only=read_only)

    def for_workers(self) -> str:
        """The store as a task argument: an absolute path (workers do not share our cwd) or the URL."""
        return self.url if self.remote else os.path.abspath(self.path)

    # ---- files (``rel`` is a '/'-separated key inside the store)
    def _key(self, rel: str) -> str:
        return f"{self.root}/{rel}" if rel else self.root

    def ref(self, rel: str) -> Path | str:
        """A local Path, or the URL of an object."""
        return self.path / rel if not self.remote else f"{self.url}/{rel}"

    def exists(self, rel: str = "") -> bool:
        if not self.remote:
            return (self.path / rel).exists() if rel else self.path.exists()
        self.fs.invalidate_cache(self._key(rel))  # listings are cached per filesystem instance (shared)
        if not rel:
            return bool(self.fs.exists(self.root))
        return bool(self.fs.isfile(self._key(rel)))

    def read_text(self, rel: str) -> str:
        """The text of a file; FileNotFoundError if there is none."""
        if not self.remote:
            return (self.path / rel).read_text()
        try:
            return self.fs.cat_file(self._key(rel)).decode()
        except FileNotFoundError:
            raise
        except OSError as exc:
            if "NoSuchKey" in str(exc) or "Not Found" in str(exc):
                raise FileNotFoundError(rel) from None
            raise

    def write_text(self, rel: str, text: str) -> None:
        """Replace a file at once (local: a temporary file renamed; object store: one PUT)."""
        if not self.remote:
            tmp = self.path / f"{rel}.{uuid.uuid4().hex}.tmp"
            tmp.write_text(text)
            os.replace(tmp, self.path / rel)
            return
        self.fs.pipe_file(self._key(rel), text.encode())

    def create(self, rel: str, text: str) -> bool:
        """Write a file only if there is none; False if there is one.

        Local: O_EXCL. S3: a conditional PUT (``If-None-Match: *``; AWS S3, MinIO, Ceph, moto honour it); a
        server that rejects the condition gets a plain PUT after an existence check (not exclusive then).
        """
        if not self.remote:
            try:
                fd = os.open(self.path / rel, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                return False
            with os.fdopen(fd, "w") as f:
                f.write(text)
            return True
        if self.exists(rel):
            return False
        if self.protocol in ("s3", "s3a"):
            try:
                self.fs.pipe_file(self._key(rel), text.encode(), mode="create")
                return True
            except FileExistsError:
                return False
            except (NotImplementedError, TypeError, ValueError):
                pass
            except OSError as exc:
                if "NotImplemented" not in str(exc) and "not implemented" not in str(exc).lower():
                    raise
        self.fs.pipe_file(self._key(rel), text.encode())
        return True

    def delete(self, rel: str) -> None:
        """Remove a file; no error if it is not there."""
        if not self.remote:
            with contextlib.suppress(FileNotFoundError):
                (self.path / rel).unlink()
            return
        with contextlib.suppress(FileNotFoundError):
            self.fs.rm_file(self._key(rel))
        self.fs.invalidate_cache(self.root)

    def mkdir(self) -> None:
        if not self.remote:
            self.path.mkdir(parents=True, exist_ok=True)
        # an object store has no directories; the bucket must exist (a clear error comes from the first write)

    def entries(self) -> list[str]:
        """The names at the top level of the store."""
        if not self.remote:
            return [p.name for p in self.path.iterdir()] if self.path.is_dir() else []
        self.fs.invalidate_cache(self.root)
        try:
            return [p.rstrip("/").rsplit("/", 1)[-1] for p in self.fs.ls(self.root, detail=False)]
        except FileNotFoundError:
            return []

    def remove_entry(self, name: str) -> None:
        if not self.remote:
            import shutil

            p = self.path / name
            shutil.rmtree(p) if p.is_dir() else p.unlink()
            return
        self.fs.rm(self._key(name), recursive=True)
        self.fs.invalidate_cache(self.root)

    def files(self, rel: str) -> set[str]:
        """Every file under ``rel``, as keys relative to it ('/'-separated), without ``*.partial`` files."""
        out: set[str] = set()
        if not self.remote:
            root = self.path / rel
            for dirpath, _, names in os.walk(root):
                sub = os.path.relpath(dirpath, root)
                for f in names:
                    if not f.endswith(".partial"):
                        out.add(f if sub == "." else f"{sub}/{f}".replace(os.sep, "/"))
            return out
        base = self._key(rel).rstrip("/") + "/"
        self.fs.invalidate_cache(self._key(rel))
        try:
            found = self.fs.find(self._key(rel))
        except FileNotFoundError:
            return out
        return {p[len(base):] for p in found if p.startswith(base)}


def location(store: str | os.PathLike | Location) -> Location:
    return store if isinstance(store, Location) else Location(store)

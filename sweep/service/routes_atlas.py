"""The atlas over HTTP, read-only: a campaign's zarr v3 store served key by key under ``/v1/campaigns/{id}/zarr``.

``GET /v1/campaigns/{id}/zarr/{key}`` answers one file of the store (``zarr.json`` metadata, a chunk
such as ``max_re_lambda/c/0/0/0/0/0``) with the same bearer-token rule as every other route (a campaign
that is not yours is 404), so that ``xarray.open_zarr(url, storage_options={"headers": {...}})`` opens
the atlas lazily through fsspec's HTTP file system, also while the campaign runs: a chunk no unit has
written is 404, which zarr reads as the fill value (``status`` 0, not computed). ``Range: bytes=a-b``
is answered with 206. Every answer has a strong ``ETag`` (the SHA-256 of the file; ``If-None-Match``
gives 304); the chunks of a campaign that succeeded with no failed unit are ``immutable`` (nothing
rewrites them), everything else (the metadata, the traced ``boundaries`` and ``boundary_panels`` groups,
which a tracing with other options replaces) must be revalidated. ``GET /v1/campaigns/{id}/zarr`` is the store's
manifest (each key, size and SHA-256), which ``sweep fetch`` copies and verifies against.

A key is a ``/``-separated list of names of ``[A-Za-z0-9_.-]`` not starting with a dot (``..``, the
lock and progress files, ``*.partial`` files are not keys), with no encoded slash in the raw path, and
it must name a regular file reached without following a symlink, inside the campaign's store.
"""


import asyncio
import hashlib
import os
import re
import stat
from collections.abc import Callable
from pathlib import Path
from typing import Any

from fastapi import APIRouter, Request, Response

__all__ = ["atlas_router", "store_manifest", "safe_key_path", "file_digest"]

_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.\-]{0,254}$")
_RANGE = re.compile(r"^bytes=(\d*)-(\d*)$")
IMMUTABLE = "private, max-age=31536000, immutable"
REVALIDATE = "private, no-cache"
REWRITTEN_GROUPS = ("boundaries", "boundary_panels", "validation")  # groups a later tracing or validation replaces
_digests: dict[tuple, str] = {}


def safe_key_path(store: Path, key: str) -> Path | None:
    """The file of ``key`` in ``store``, or None if the key is not a plain, symlink-free path to a regular file."""
    parts = key.split("/")
    if not key or len(parts) > 32 or any(not _NAME.match(p) or p.endswith(".partial") for p in parts):
        return None
    path = store
    try:
        for part in parts:
            path = path / part
            mode = os.lstat(path).st_mode
            if stat.S_ISLNK(mode):
                return None
        if not stat.S_ISREG(mode):
            return None
        real, root = os.path.realpath(path), os.path.realpath(store)
    except OSError:
        return None
    if os.path.commonpath([real, root]) != root:
        return None
    return path


def file_digest(path: Path) -> tuple[bytes, str]:
    """The bytes of a file (opened without following a symlink) and their SHA-256, cached per (inode, mtime, size)."""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    with os.fdopen(fd, "rb") as f:
        s = os.fstat(f.fileno())
        data = f.read()
    key = (os.fspath(path), s.st_ino, s.st_mtime_ns, s.st_size)
    digest = _digests.get(key)
    if digest is None or len(data) != s.st_size:
        digest = hashlib.sha256(data).hexdigest()
        if len(_digests) > 200_000:
            _digests.clear()
        _digests[key] = digest
    return data, digest


def store_manifest(store: Path) -> list[dict[str, Any]]:
    """Every key of the store (sorted) with its size and SHA-256; no hidden, partial or symlinked files."""
    out = []
    if not store.is_dir():
        return out
    for dirpath, dirnames, filenames in os.walk(store, followlinks=False):
        dirnames[:] = sorted(d for d in dirnames if _NAME.match(d))
        rel = Path(dirpath).relative_to(store)
        for name in sorted(filenames):
            key = (rel / name).as_posix() if rel.parts else name
            path = safe_key_path(store, key)
            if path is None:
                continue
            try:
                data, digest = file_digest(path)
            except OSError:  # removed meanwhile (an uncommit)
                continue
            out.append({"key": key, "size": len(data), "sha256": digest})
    return out


def _byte_range(header: str | None, size: int) -> tuple[int, int] | None | bool:
    """(start, stop) of a single ``bytes=`` range; None without one; False if it cannot be satisfied."""
    if not header:
        return None
    m = _RANGE.match(header.strip())
    if not m or (not m[1] and not m[2]):
        return None  # not a form we answer: the whole file (allowed by RFC 9110)
    if m[1]:
        start = int(m[1])
        stop = min(int(m[2]) + 1, size) if m[2] else size
    else:
        start, stop = max(size - int(m[2]), 0), size
    if start >= size or stop <= start:
        return False
    return start, stop


def atlas_router(prefix: str, user_dep, visible: Callable[[str, Any], dict[str, Any]], problem,
                 responses: Callable[..., dict] = lambda *codes: {}) -> APIRouter:
    """The routes (``user_dep``: the bearer-token dependency; ``visible(cid, user)``: the row or a 404;
    ``responses(*codes)``: the documented error responses, as the other routes declare them)."""
    router = APIRouter(prefix=prefix, tags=["atlas"])

    def not_found(cid: str, key: str):
        return problem(404, "Not found", f"no key {key!r} in the atlas of {cid}", kind="not-found")

    def cache_control(row: dict[str, Any], key: str) -> str:
        done = row["state"] == "succeeded" and not row["units_failed"] and not row["resubmit_requested"]
        # the traced boundaries' and the validation's groups are rewritten by a run with other options (or a rerun)
        rewritten = key.rsplit("/", 1)[-1] == "zarr.json" or key.split("/", 1)[0] in REWRITTEN_GROUPS
        return IMMUTABLE if done and not rewritten else REVALIDATE

    @router.get("/campaigns/{cid}/zarr", summary="the atlas store's manifest: every key, its size and SHA-256",
                responses=responses(404))
    async def manifest(cid: str, user: user_dep) -> dict[str, Any]:
        row = visible(cid, user)
        files = await asyncio.to_thread(store_manifest, Path(row["store"]))
        return {"campaign_id": cid, "state": row["state"], "spec_hash": row["spec_hash"],
                "complete": row["state"] == "succeeded" and not row["resubmit_requested"], "files": files}

    @router.api_route("/campaigns/{cid}/zarr/{key:path}", methods=["GET"], operation_id="atlas_key",
                      summary="one key of the atlas store (zarr v3 metadata or a chunk); Range and ETag supported",
                      responses={**responses(404, 416),
                                 200: {"description": "the key's bytes",
                                       "content": {"application/octet-stream": {}, "application/json": {}}},
                                 206: {"description": "the requested byte range",
                                       "content": {"application/octet-stream": {}, "application/json": {}}},
                                 304: {"description": "not modified (If-None-Match)"}})
    async def key(cid: str, key: str, request: Request, user: user_dep) -> Response:
        row = visible(cid, user)
        raw = request.scope.get("raw_path", b"").lower()
        if b"%2f" in raw or b"%5c" in raw or b"%00" in raw or "\\" in key:
            raise not_found(cid, key)
        path = safe_key_path(Path(row["store"]), key)
        if path is None:
            raise not_found(cid, key)
        try:
            data, digest = await asyncio.to_thread(file_digest, path)
        except OSError:
            raise not_found(cid, key) from None
        etag = f'"{digest}"'
        headers = {"ETag": etag, "Cache-Control": cache_control(row, key), "Accept-Ranges": "bytes"}
        media = "application/json" if key.endswith(".json") else "application/octet-stream"
        inm = request.headers.get("if-none-match")
        if inm and (inm.strip() == "*" or etag in [t.strip().removeprefix("W/") for t in inm.split(",")]):
            return Response(status_code=304, headers=headers)
        rng = _byte_range(request.headers.get("range"), len(data))
        if rng is False:
            return Response(status_code=416, headers={**headers, "Content-Range": f"bytes */{len(data)}"})
        status = 200
        if rng is not None:
            start, stop = rng
            headers["Content-Range"] = f"bytes {start}-{stop - 1}/{len(data)}"
            data, status = data[start:stop], 206
        if request.method == "HEAD":
            headers["Content-Length"] = str(len(data))
            return Response(status_code=status, headers=headers, media_type=media)
        return Response(data, status_code=status, headers=headers, media_type=media)

    router.add_api_route("/campaigns/{cid}/zarr/{key:path}", key, methods=["HEAD"], operation_id="atlas_key_head",
                         include_in_schema=False)
    return router

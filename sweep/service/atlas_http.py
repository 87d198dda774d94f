"""A campaign's atlas read from another machine: opened lazily over HTTP, or copied to a local zarr store.

:func:`open_remote_atlas` is ``xarray.open_zarr`` on ``{server}/v1/campaigns/{id}/zarr`` with the bearer
token in the request headers (fsspec's HTTP file system; chunks are fetched when they are computed on); a
GET or HEAD the service answers 429 (its request-rate limit) is asked again after the response's
``Retry-After`` (:func:`wait_out_429`, a middleware of fsspec's aiohttp session, for up to
:data:`MAX_READ_WAIT` seconds per request), so a computation that fetches many chunks at once slows down to
the user's request rate instead of failing.
:func:`fetch_atlas` copies the store key by key from its manifest (``GET .../zarr``): every file is checked
against the response's ``ETag`` (the SHA-256 of the server's file) and, for a finished campaign, the
manifest's SHA-256 as it arrives (a file of a running campaign may have changed since the manifest: the
metadata's time of the last commit), written to a temporary name and
renamed into place, so an interrupted copy is resumed by running it again (files already present with the
right digest are skipped, metadata is written last). Behind ``sweep open ID`` and ``sweep fetch ID -o DIR``.
"""

from __future__ import annotations

import asyncio
import hashlib
import logging
import os
import re
import time
from pathlib import Path
from typing import Any

from sweep.errors import InputError
from sweep.service.client import (
    IDEMPOTENT,
    ServiceClient,
    ServiceError,
    resolve_server,
    resolve_token,
    retry_after,
)

__all__ = ["atlas_url", "open_remote_atlas", "fetch_atlas", "FetchResult", "wait_out_429"]

log = logging.getLogger(__name__)
_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.\-]{0,254}$")
_ID = re.compile(r"^[A-Za-z0-9_\-]{1,100}$")


def atlas_url(server: str, cid: str) -> str:
    return f"{server.rstrip('/')}/v1/campaigns/{cid}/zarr"


def _check_id(cid: str) -> str:
    if not _ID.match(cid):
        raise InputError(f"`ID` must be a campaign id (letters, digits, _ and -; got {cid!r})")
    return cid


MAX_READ_WAIT = 300.0  # seconds one request of a lazy read may spend waiting out 429s before it fails


async def wait_out_429(request, handler):
    """aiohttp client middleware: a GET or HEAD answered 429 with a ``Retry-After`` the client accepts
    (:func:`sweep.service.client.retry_after`: at most a minute) is sent again after it, for as long as the
    request has waited less than :data:`MAX_READ_WAIT` in all; any other response, or the 429 past that, is
    returned as it is (fsspec then raises it). A lazy read is a bulk read of many chunks, each one request:
    unlike the CLI's one-off requests (at most ``RATE_RETRIES`` waits), it is bounded by time, not by count,
    so chunks that queue behind each other for the user's bucket do not fail the read. Each wait is logged
    (INFO, this module's logger)."""
    start = time.monotonic()
    response = await handler(request)
    while response.status == 429 and request.method.upper() in IDEMPOTENT:
        wait = retry_after(response)
        if wait is None or time.monotonic() - start + wait > MAX_READ_WAIT:
            break
        response.release()
        log.info("429 for %s %s: asked again after its Retry-After of %g s", request.method, request.url.path, wait)
        await asyncio.sleep(max(wait, 0.1))
        response = await handler(request)
    return response


def open_remote_atlas(cid: str, *, server: str | None = None, token: str | None = None,
                      token_file: str | None = None):
    """The atlas of campaign ``cid`` on ``server`` as a lazy xarray Dataset (also while the campaign runs)."""
    import xarray as xr

    server = resolve_server(server)
    token = token if token is not None else resolve_token(token_file)
    url = atlas_url(server, _check_id(cid))
    with ServiceClient(server, token) as c:  # a clear error (404, 401) before zarr's own
        c.request("GET", f"/campaigns/{cid}")
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    options = {"headers": headers, "client_kwargs": {"middlewares": (wait_out_429,)}}
    return xr.open_zarr(url, storage_options=options, consolidated=True)


class FetchResult(dict):
    """``files``, ``fetched``, ``skipped``, ``bytes`` (fetched), ``complete`` (the campaign had finished)."""


def _local(out: Path, key: str) -> Path:
    parts = key.split("/")
    if not parts or any(not _NAME.match(p) for p in parts):
        raise ServiceError(f"the service listed a key that is not a plain path: {key!r}")
    return out.joinpath(*parts)


def _sha(path: Path) -> str | None:
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return None


def fetch_atlas(cid: str, out: str | os.PathLike, *, server: str | None = None, token: str | None = None,
                token_file: str | None = None, progress: bool = True) -> FetchResult:
    """Copy the atlas of ``cid`` into the local store ``out`` (resumable, every file verified)."""
    import httpx

    server = resolve_server(server)
    token = token if token is not None else resolve_token(token_file)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"`-o`: {os.fspath(out)!r} exists and is not a directory")
    with ServiceClient(server, token, timeout=120) as c:
        manifest: dict[str, Any] = c.request("GET", f"/campaigns/{_check_id(cid)}/zarr")
        files = manifest["files"]
        if not files:
            raise ServiceError(f"campaign {cid} has no atlas yet (it has not started)")
        # chunks first, metadata (zarr.json) last: a store whose metadata is there has its chunks
        files.sort(key=lambda f: (f["key"].rsplit("/", 1)[-1] == "zarr.json", f["key"].count("/") * -1, f["key"]))
        todo = [f for f in files if _sha(_local(out, f["key"])) != f["sha256"]]
        total = sum(f["size"] for f in todo)
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=total, unit="B", unit_scale=True, desc=f"fetch {cid}", leave=True)
        fetched = 0
        try:
            for f in todo:
                target = _local(out, f["key"])
                try:
                    r = c.send("GET", f"/campaigns/{cid}/zarr/{f['key']}")  # waits out a 429's Retry-After
                except httpx.HTTPError as exc:
                    raise ServiceError(f"lost the service while fetching {f['key']}: {exc} (run again to "
                                       f"resume)") from None
                if r.status_code == 404:  # uncommitted meanwhile (a retried unit): the next fetch gets it
                    continue
                if r.status_code != 200:
                    raise ServiceError(f"{r.status_code} fetching {f['key']}: {r.text[:200]}", r.status_code)
                digest = hashlib.sha256(r.content).hexdigest()
                etag = r.headers.get("etag", "").strip('"')
                if digest != etag:
                    raise ServiceError(f"{f['key']}: the bytes received do not match their ETag (sha256 "
                                       f"{digest[:12]}..., ETag {etag[:12]}...): nothing written for it; run "
                                       f"again to resume")
                if digest != f["sha256"] and manifest.get("complete"):
                    # a finished atlas never changes: bytes other than the manifest's are not the atlas's
                    raise ServiceError(f"{f['key']}: the bytes received do not match the manifest's SHA-256 "
                                       f"(sha256 {digest[:12]}..., manifest {f['sha256'][:12]}...): nothing "
                                       f"written for it; run again to resume")
                target.parent.mkdir(parents=True, exist_ok=True)
                tmp = target.with_name(target.name + ".fetching")
                tmp.write_bytes(r.content)
                os.replace(tmp, target)
                fetched += len(r.content)
                if bar is not None:
                    bar.update(f["size"])
        finally:
            if bar is not None:
                bar.close()
    return FetchResult(files=len(files), fetched=len(todo), skipped=len(files) - len(todo), bytes=fetched,
                       complete=bool(manifest.get("complete")))

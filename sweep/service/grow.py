"""The service's side of growing an atlas: ``POST /v1/campaigns?grows=ID`` (docs/extend.md).

A submitted spec that grows the atlas of one of the user's campaigns (every grid value of it kept, nothing
else changed: :func:`sweep.extend.grown_spec`) gets the atlas of the grown spec, named by its hash as every
service atlas is, made from the parent's without copying data: every file of the parent's store is
hard-linked into a fresh directory, which is renamed into place in one step. Nothing in the store is ever
rewritten in place (chunks and metadata are written to a new file and renamed, or deleted), so the parent's
atlas stays as it was while the new one is grown by the ordinary campaign (:class:`sweep.runner.Campaign`
with ``extend=True``: the re-layout, then only the new units).
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import shutil
from pathlib import Path
from typing import Any

from sweep.errors import InputError, StoreError
from sweep.extend import JOURNAL_NAME, grown_spec
from sweep.spec import CampaignSpec, parse_spec
from sweep.store import LOCK_NAME

__all__ = ["grow_atlas"]

WRITING = ("running", "cancelling")


def grow_atlas(parent: dict[str, Any], spec: CampaignSpec, store: Path, db) -> bool:
    """Make ``store`` (the grown spec's atlas) from the atlas of the campaign row ``parent``. True if made.

    Raises InputError (422: not a growth, naming the fields; no atlas yet) or StoreError (409: the parent's
    atlas is being written). Nothing is written when it raises."""
    grown_spec(parse_spec(json.loads(parent["spec_json"])), spec)  # refusals name the fields
    src = Path(parent["store"])
    if not (src / "zarr.json").exists():
        raise InputError(f"`grows`: campaign {parent['id']} has no atlas yet; grow it once it has computed")
    busy = db.one(f"SELECT id FROM campaigns WHERE spec_hash = ? AND state IN {WRITING!r}", (parent["spec_hash"],))
    if busy is not None or (src / JOURNAL_NAME).exists():
        raise StoreError(f"the atlas of campaign {parent['id']} is being written; grow it once that has finished")
    if (store / "zarr.json").exists():
        return False  # the grown spec's atlas is there already: the campaign continues it
    tmp = store.with_name(f".{store.name}.linking-{secrets.token_hex(4)}")
    try:
        for dirpath, _dirs, names in os.walk(src):
            rel = Path(dirpath).relative_to(src)
            (tmp / rel).mkdir(parents=True, exist_ok=True)
            for name in names:
                if rel == Path(".") and name == LOCK_NAME or name.endswith((".partial", ".tmp")):
                    continue
                os.link(Path(dirpath) / name, tmp / rel / name)
        try:
            os.rename(tmp, store)
        except OSError:  # made meanwhile by another submission of the same grown spec
            if not (store / "zarr.json").exists():
                raise
            return False
        return True
    finally:
        with contextlib.suppress(FileNotFoundError):
            shutil.rmtree(tmp)

"""sweep: stability atlases of topological edge solitons in the driven-damped nonlinear SSH lattice.

The campaign API is imported lazily (``import sweep`` does not import dask, zarr or xarray)::

    store = sweep.run("examples/quick.toml")   # create or continue the atlas; returns the store path
    store = sweep.resume("atlas.zarr")          # continue from the spec stored in the atlas
    ds = sweep.open_atlas("atlas.zarr")         # a plain xarray.Dataset (lazy, dask-backed)
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from workers import __version__

__all__ = ["__version__", "run", "resume", "open_atlas"]

if TYPE_CHECKING:  # pragma: no cover
    import xarray


def run(spec_or_path, *, workers: int | None = None, scheduler: str | None = None, progress: bool = True,
        client=None, cluster=None) -> str:
    """Create or continue the atlas of a spec (a TOML/JSON path, a dict or a spec model); returns the store path.

    ``cluster``: a deploy config file (or its dict), started and closed here, as ``sweep run --cluster``.
    """
    from sweep.runner import run_campaign

    return run_campaign(spec_or_path, workers=workers, scheduler=scheduler, progress=progress, client=client,
                        cluster_config=cluster).store


def resume(store, *, workers: int | None = None, scheduler: str | None = None, progress: bool = True,
           client=None, cluster=None) -> str:
    """Continue an atlas from the spec stored in it; returns the store path."""
    from sweep.runner import resume_campaign

    return resume_campaign(store, workers=workers, scheduler=scheduler, progress=progress, client=client,
                           cluster_config=cluster).store


def open_atlas(store, *, server: str | None = None, token: str | None = None) -> xarray.Dataset:
    """The atlas as a plain xarray Dataset, read lazily (the same as ``xarray.open_zarr(store)``).

    ``store``: a local path or a URL (``s3://bucket/atlas.zarr``; credentials and endpoint from the
    standard environment, e.g. AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY, AWS_ENDPOINT_URL). With
    ``server`` (a ``sweep serve`` URL), ``store`` is a campaign id, read over HTTP with ``token`` (default
    ``$SWEEP_TOKEN`` or the file named by ``$SWEEP_TOKEN_FILE``).
    """
    if server is not None:
        from sweep.service.atlas_http import open_remote_atlas

        return open_remote_atlas(str(store), server=server, token=token)
    from sweep.store import open_dataset

    return open_dataset(store)

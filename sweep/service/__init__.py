"""``sweep serve``: submitted campaigns as a service (an HTTP queue on top of the campaign engine).

    app.py        the FastAPI application (``/v1``), problem details, the OpenAPI schema
    models.py     the request / response models (the spec itself is :class:`sweep.spec.CampaignSpec`)
    db.py         the state: one SQLite file (WAL, durable commits) in a local state directory
    auth.py       bearer tokens, stored hashed, compared in constant time
    dispatcher.py the one scheduler loop that changes campaign states; the dask client and its health
    engine.py     the asynchronous unit driver on top of :mod:`sweep.runner` and :mod:`sweep.store`
    config.py     the service settings (limits, caps, timeouts)
    client.py     the HTTP client behind ``sweep submit | campaigns | watch | cancel``

Nothing here is imported by ``import sweep``; the service needs fastapi and uvicorn.
"""

from __future__ import annotations

__all__: list[str] = []

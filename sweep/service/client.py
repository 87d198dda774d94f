"""A small HTTP client of the service (behind ``sweep submit | campaigns | watch | cancel``).

The server URL: ``--server``, else ``$SWEEP_SERVER``, else ``http://127.0.0.1:8750``. The token:
``--token-file``, else ``$SWEEP_TOKEN``, else the file named by ``$SWEEP_TOKEN_FILE``; none on an open
(loopback, token-less) service.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from sweep.errors import InputError, SweepError

__all__ = ["ServiceClient", "ServiceError", "resolve_server", "resolve_token", "DEFAULT_SERVER"]

DEFAULT_SERVER = "http://127.0.0.1:8750"


class ServiceError(SweepError):
    """An error response of the service (its problem details' detail), or the service cannot be reached."""

    def __init__(self, message: str, status: int | None = None, problem: dict | None = None):
        super().__init__(message)
        self.status, self.problem = status, problem or {}


def resolve_server(server: str | None) -> str:
    return (server or os.environ.get("SWEEP_SERVER") or DEFAULT_SERVER).rstrip("/")


def resolve_token(token_file: str | None) -> str | None:
    if token_file:
        try:
            return Path(token_file).read_text().strip()
        except OSError as exc:
            raise InputError(f"`--token-file`: cannot read {token_file!r}: {exc.strerror}") from None
    if os.environ.get("SWEEP_TOKEN"):
        return os.environ["SWEEP_TOKEN"].strip()
    if os.environ.get("SWEEP_TOKEN_FILE"):
        try:
            return Path(os.environ["SWEEP_TOKEN_FILE"]).read_text().strip()
        except OSError as exc:
            raise InputError(f"`SWEEP_TOKEN_FILE`: cannot read it: {exc.strerror}") from None
    return None


class ServiceClient:
    def __init__(self, server: str, token: str | None = None, timeout: float = 30.0):
        import httpx

        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.server = server
        self.http = httpx.Client(base_url=server + "/v1", headers=headers, timeout=timeout)

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> ServiceClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def request(self, method: str, path: str, **kw) -> Any:
        import httpx

        try:
            r = self.http.request(method, path, **kw)
        except httpx.HTTPError as exc:
            raise ServiceError(f"cannot reach the service at {self.server}: {exc}") from None
        if r.status_code >= 400:
            try:
                problem = r.json()
            except ValueError:
                problem = {"detail": r.text[:300]}
            detail = problem.get("detail") or problem.get("title") or r.reason_phrase
            raise ServiceError(f"{r.status_code} {problem.get('title', r.reason_phrase)}: {detail}", r.status_code,
                               problem)
        return r.json() if r.content else None

    def submit(self, spec_path: Path, *, priority: int = 0, idempotency_key: str | None = None) -> dict:
        try:
            body = spec_path.read_bytes()
        except OSError as exc:
            raise InputError(f"`SPEC`: cannot read {os.fspath(spec_path)!r}: {exc.strerror}") from None
        ctype = "application/json" if spec_path.suffix.lower() == ".json" else "application/toml"
        headers = {"Content-Type": ctype}
        if idempotency_key:
            headers["Idempotency-Key"] = idempotency_key
        return self.request("POST", "/campaigns", content=body, headers=headers, params={"priority": priority})

    def stream_events(self, cid: str, after: int = 0) -> Iterator[dict]:
        """Server-sent events of a campaign until it ends (reconnecting with ``Last-Event-ID`` if dropped)."""
        import httpx

        last, failures = after, 0
        while True:
            try:
                with self.http.stream("GET", f"/campaigns/{cid}/events", params={"after": last},
                                      headers={"Accept": "text/event-stream", "Last-Event-ID": str(last)},
                                      timeout=httpx.Timeout(30.0, read=60.0)) as r:
                    if r.status_code >= 400:
                        r.read()
                        self._raise(r)
                    failures = 0
                    kind, data = None, []
                    for line in r.iter_lines():
                        if line == "":
                            if kind == "end":
                                return
                            if data:
                                event = json.loads("\n".join(data))
                                last = event["seq"]
                                yield event
                            kind, data = None, []
                        elif line.startswith("event:"):
                            kind = line[6:].strip()
                        elif line.startswith("data:"):
                            data.append(line[5:].strip())
            except httpx.HTTPError as exc:
                failures += 1
                if failures > 5:
                    raise ServiceError(f"lost the event stream of {cid}: {exc}") from None
                import time

                time.sleep(min(2 ** failures * 0.25, 5))

    @staticmethod
    def _raise(r) -> None:
        try:
            problem = r.json()
        except ValueError:
            problem = {}
        raise ServiceError(f"{r.status_code} {problem.get('title', '')}: {problem.get('detail', '')}", r.status_code,
                           problem)

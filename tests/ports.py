"""Ports for the tests without the probe-then-bind race of "bind port 0, close, hand the number on".

- A server the test starts binds port 0 itself and reports the port it got: ``sweep serve --port 0`` logs
  uvicorn's ``Uvicorn running on http://127.0.0.1:PORT`` (:func:`uvicorn_port`); ``dask scheduler --port 0
  --scheduler-file F`` writes its address into F (:func:`scheduler_file_address`).
- An address where nothing answers (a scheduler that is down) is :func:`refused_port`: a socket bound there
  and never listening, held for as long as the test needs it. The kernel answers every connection with a
  reset (refused), and no other process can bind the port meanwhile (unlike a port probed and closed,
  which anything may take before the test uses it).
- A server that must stop and start again on the same address (a scheduler the test kills and restarts)
  gets a :class:`PortReservation`: the same, with ``SO_REUSEADDR``, so the server (tornado and uvicorn set
  it too) can bind and listen on the reserved port while the reservation holds it, and between two of its
  lives the port stays reserved (connections refused) instead of free for anyone.
"""

from __future__ import annotations

import contextlib
import json
import re
import socket
from collections.abc import Iterator
from pathlib import Path

__all__ = ["PortReservation", "refused_port", "scheduler_file_address", "uvicorn_port"]


@contextlib.contextmanager
def refused_port() -> Iterator[int]:
    """A port of 127.0.0.1 that refuses every connection, and that nothing else can bind, while in the context."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))  # never listen(): a SYN to it is answered with RST
        yield s.getsockname()[1]


class PortReservation:
    """A port of 127.0.0.1 kept for a server (with ``SO_REUSEADDR``) that may stop and start on it again.

    While no server listens on it, connections are refused; a socket without ``SO_REUSEADDR`` cannot bind
    it, and the kernel does not hand it out for port 0. :meth:`close` when the server is gone for good."""

    def __init__(self):
        self._socket = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._socket.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._socket.bind(("127.0.0.1", 0))
        self.port: int = self._socket.getsockname()[1]

    def close(self) -> None:
        self._socket.close()

    def __enter__(self) -> PortReservation:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def uvicorn_port(log: str, host: str = "127.0.0.1", scheme: str = "http") -> int | None:
    """The port that ``sweep serve --port 0`` bound, from uvicorn's start-up line in its log (None: not yet)."""
    found = re.search(rf"Uvicorn running on {scheme}://{re.escape(host)}:(\d+)", log)
    return int(found.group(1)) if found else None


def scheduler_file_address(path: str | Path) -> str | None:
    """The address in a ``dask scheduler --scheduler-file`` (None while it is not written yet)."""
    try:
        return json.loads(Path(path).read_text())["address"]
    except (OSError, ValueError, KeyError):
        return None

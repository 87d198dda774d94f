"""``sweep serve`` (the campaign service, and ``serve token add | revoke | list``) and its clients:
``sweep submit``, ``sweep campaigns``, ``sweep watch``, ``sweep cancel``.

The service keeps its state (SQLite, the atlases, its log) in ``--state DIR`` (default ``$SWEEP_STATE``
or ``./sweep-state``), which must be on a local disk. See docs/service.md.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import logging
import os
import sys
import time
from pathlib import Path

from sweep.errors import InputError
from sweep.validate import duration_arg, int_at_least

__all__ = ["register"]


def _state_dir(text: str | None) -> Path:
    return Path(text or os.environ.get("SWEEP_STATE") or "sweep-state")




def _positive_float(name: str):
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise InputError(f"`{name}` must be a positive number (got {text!r})") from None
        if not value > 0 or value == float("inf"):
            raise InputError(f"`{name}` must be a positive number (got {value})")
        return value

    return parse


def _client_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--server", metavar="URL", help="the service (default $SWEEP_SERVER or http://127.0.0.1:8750)")
    p.add_argument("--token-file", metavar="FILE", help="file holding the bearer token (default $SWEEP_TOKEN, "
                                                         "or the file named by $SWEEP_TOKEN_FILE)")
    p.add_argument("--json", action="store_true", help="print JSON")


def register(subparsers) -> None:
    from sweep.service.config import ServiceConfig

    d = ServiceConfig(Path("."))
    p = subparsers.add_parser("serve", help="run the campaign service (HTTP API under /v1)")
    p.add_argument("--state", metavar="DIR", help="state directory on a local disk (default $SWEEP_STATE or "
                                                  "./sweep-state)")
    p.add_argument("--atlas-dir", metavar="DIR", help="where the atlases go (default STATE/atlases); with workers "
                                                      "on other hosts, a filesystem they share")
    p.add_argument("--host", default=d.host, help=f"address to bind (default {d.host}; a non-loopback address "
                                                  f"needs a token)")
    p.add_argument("--port", type=int_at_least("--port", 0), default=d.port, help=f"port (default {d.port})")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--scheduler", metavar="ADDRESS", help="a running dask scheduler (default: an embedded cluster)")
    g.add_argument("--workers", type=int_at_least("--workers", 0), metavar="N",
                   help="workers of the embedded cluster (default: one per core)")
    p.add_argument("--max-running", type=int_at_least("--max-running", 0), default=d.max_running,
                   help=f"campaigns running at once, all users (default {d.max_running}; 0 holds the queue)")
    p.add_argument("--user-max-queued", type=int_at_least("--user-max-queued", 0), default=d.user_max_queued,
                   help=f"queued campaigns per user (default {d.user_max_queued})")
    p.add_argument("--user-max-running", type=int_at_least("--user-max-running", 0), default=d.user_max_running,
                   help=f"running campaigns per user (default {d.user_max_running})")
    p.add_argument("--max-points", type=int_at_least("--max-points", 0), default=d.max_points,
                   help=f"grid points of one campaign (default {d.max_points:,})")
    p.add_argument("--max-cells", type=int_at_least("--max-cells", 0), default=d.max_cells,
                   help=f"lattice cells of one campaign, the verdict's largest lattice included "
                        f"(default {d.max_cells})")
    p.add_argument("--max-body-bytes", type=int_at_least("--max-body-bytes", 0), default=d.max_body_bytes,
                   help=f"size of a submitted spec (default {d.max_body_bytes})")
    p.add_argument("--cancel-timeout", type=_positive_float("--cancel-timeout"), default=d.cancel_timeout,
                   help=f"seconds the units in flight of a cancelled campaign may take (default {d.cancel_timeout:g})")
    p.add_argument("--tls-cert", metavar="FILE", help="serve HTTPS with this certificate (PEM; with --tls-key)")
    p.add_argument("--tls-key", metavar="FILE", help="the private key of --tls-cert (PEM)")
    p.add_argument("--behind-tls-proxy", action="store_true",
                   help="allow a non-loopback --host without --tls-cert: a TLS-terminating proxy is in front")
    p.add_argument("--max-connections", type=int_at_least("--max-connections", 1), default=d.max_connections,
                   help=f"open HTTP connections; past it the longest idle one is closed (default {d.max_connections})")
    p.add_argument("--header-timeout", type=_positive_float("--header-timeout"), default=d.header_timeout,
                   help=f"seconds a request head (request line and headers) may take to arrive "
                        f"(default {d.header_timeout:g})")
    p.add_argument("--body-timeout", type=_positive_float("--body-timeout"), default=d.body_timeout,
                   help=f"seconds a request body may take to arrive after its head (default {d.body_timeout:g})")
    p.add_argument("--handshake-timeout", type=_positive_float("--handshake-timeout"), default=d.handshake_timeout,
                   help=f"seconds a TLS handshake (--tls-cert) may take (default {d.handshake_timeout:g})")
    p.add_argument("--rate-limit", type=_positive_float("--rate-limit"), default=d.rate_limit, metavar="PER_SECOND",
                   help=f"requests a second per user (per client address without a valid token), sustained; "
                        f"over it 429 with Retry-After (default {d.rate_limit:g})")
    p.add_argument("--rate-burst", type=int_at_least("--rate-burst", 1), default=d.rate_burst, metavar="N",
                   help=f"requests at once within --rate-limit (the bucket's size; default {d.rate_burst})")
    p.add_argument("--user-max-polls", type=int_at_least("--user-max-polls", 1), default=d.user_max_polls,
                   metavar="N", help=f"long polls (`?wait=`) waiting at once per user; one more gets 429 "
                                     f"(default {d.user_max_polls})")
    p.add_argument("--worker-nice", type=int_at_least("--worker-nice", 0, 19), default=d.worker_nice, metavar="N",
                   help=f"nice value added to the embedded cluster's workers and the summary process, so that "
                        f"the API answers first (default {d.worker_nice}; 0 on a machine they need not share)")
    p.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    p.add_argument("--access-log", action="store_true", help="log every request (method, path, status)")
    p.add_argument("--log-max-bytes", type=int_at_least("--log-max-bytes", 1024), default=d.log_max_bytes,
                   help=f"service.log rotates at this size, 5 old files kept (default {d.log_max_bytes:,})")
    p.set_defaults(func=_serve)
    sub = p.add_subparsers(dest="serve_command", metavar="token")
    t = sub.add_parser("token", help="manage bearer tokens: add | revoke | list")
    tsub = t.add_subparsers(dest="token_command", metavar="ACTION", required=True)
    a = tsub.add_parser("add", help="create a token for a user (printed once; only its hash is stored)")
    a.add_argument("user", metavar="USER")
    a.add_argument("--admin", action="store_true", help="the user sees and manages every campaign")
    a.add_argument("--expires", type=duration_arg, metavar="DURATION",
                   help="valid for this long (90s, 30m, 12h, 30d, 2w; default: until revoked)")
    a.add_argument("--state", metavar="DIR", default=argparse.SUPPRESS)
    a.set_defaults(func=_token_add)
    r = tsub.add_parser("revoke", help="revoke a token (by its id) or every token of a user")
    r.add_argument("which", metavar="USER_OR_ID")
    r.add_argument("--state", metavar="DIR", default=argparse.SUPPRESS)
    r.set_defaults(func=_token_revoke)
    li = tsub.add_parser("list", help="list tokens (ids, users; never the tokens)")
    li.add_argument("--state", metavar="DIR", default=argparse.SUPPRESS)
    li.set_defaults(func=_token_list)

    p = subparsers.add_parser("submit", help="submit a campaign spec to a service")
    p.add_argument("spec", metavar="SPEC", nargs="?", help="campaign spec (.toml or .json); with --grows, "
                                                           "optional: a spec of the grown grid")
    p.add_argument("--grows", metavar="ID", help="grow the atlas of your campaign ID: its grid plus the values of "
                                                 "SPEC and of --gamma/--h/--c1/--omega/--branch (docs/extend.md)")
    for axis in _GROW_AXES:
        p.add_argument(f"--{axis}", metavar="V,...", default=None,
                       help=f"with --grows: {axis} values to add (comma-separated" + (", or both)" if axis == "branch"
                                                                                       else ")"))
    p.add_argument("--priority", type=int, default=0, help="higher starts first among your campaigns")
    p.add_argument("--idempotency-key", metavar="KEY", help="resending with the same key never makes a second one")
    p.add_argument("--watch", action="store_true",
                   help="then follow it as `sweep watch` does (after the id and the \"submitted\" line); exit 0 if "
                        "it succeeded")
    p.add_argument("--lines", action="store_true", help="with --watch: one line per change instead of a bar")
    _client_options(p)
    p.set_defaults(func=_submit)

    p = subparsers.add_parser("campaigns", help="list your campaigns on a service")
    p.add_argument("--state", choices=["queued", "running", "cancelling", "succeeded", "failed", "cancelled"])
    _client_options(p)
    p.set_defaults(func=_campaigns)

    p = subparsers.add_parser(
        "watch", help="a live progress bar of a campaign (from its event stream)",
        description="Follow a campaign until it ends: a bar on stderr when stderr is a terminal, else one line per "
                    "change (ID DONE/TOTAL STATE[, RATE pt/s, ETA M:SS]). A watch of a campaign that is already "
                    "running starts at its current progress and never moves back; the rate and ETA are the "
                    "service's (of the current run). Exit 0 if it succeeded, 1 if it failed or was cancelled.")
    p.add_argument("id", metavar="ID")
    p.add_argument("--from-start", action="store_true",
                   help="replay the campaign's history from its first event (default: from its current progress)")
    p.add_argument("--lines", action="store_true",
                   help="one line per change (ID DONE/TOTAL STATE[, RATE pt/s, ETA M:SS]) instead of a bar; the "
                        "default when stderr is not a terminal")
    _client_options(p)
    p.set_defaults(func=_watch)

    p = subparsers.add_parser("cancel", help="cancel a campaign (running ones finish their units in flight)")
    p.add_argument("id", metavar="ID")
    _client_options(p)
    p.set_defaults(func=_cancel)

    p = subparsers.add_parser("resubmit", help="queue a finished campaign again (computes only what is missing)")
    p.add_argument("id", metavar="ID")
    p.add_argument("--retry-failed", action="store_true", help="compute the failed units again")
    _client_options(p)
    p.set_defaults(func=_resubmit)

    p = subparsers.add_parser("priority", help="change a campaign's priority (orders your queued campaigns)")
    p.add_argument("id", metavar="ID")
    p.add_argument("priority", type=int_at_least("PRIORITY", -100), metavar="PRIORITY",
                   help="-100 to 100; higher starts first")
    _client_options(p)
    p.set_defaults(func=_priority)

    p = subparsers.add_parser("open", help="open a campaign's atlas over HTTP (lazily) and print it")
    p.add_argument("id", metavar="ID")
    _client_options(p)
    p.set_defaults(func=_open)

    p = subparsers.add_parser("fetch", help="copy a campaign's atlas to a local zarr store (resumable, verified)")
    p.add_argument("id", metavar="ID")
    p.add_argument("-o", "--output", required=True, metavar="DIR", help="the local store (e.g. atlas.zarr)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    _client_options(p)
    p.set_defaults(func=_fetch)


# ---------------------------------------------------------------- the service
def _private_state(state: Path) -> None:
    """Everything the service keeps (the database holds every spec and the token hashes) is its account's
    only: umask 077 from now on, the state directory 0700 and what is already in it 0600."""
    from sweep.service.guard import private_state

    os.umask(0o077)
    state.mkdir(mode=0o700, parents=True, exist_ok=True)
    private_state(state, *(state / name for name in ("sweep-service.sqlite", "sweep-service.sqlite-wal",
                                                     "sweep-service.sqlite-shm", "service.log", "service.lock",
                                                     "cluster", "cluster/scheduler.json", "atlases")))


def _open_db(args):
    from sweep.service.config import check_local
    from sweep.service.db import Database

    state = _state_dir(args.state)
    _private_state(state)
    check_local(state)
    return Database(state / "sweep-service.sqlite")


def _token_add(args) -> int:
    from sweep.service.auth import add_token

    if not args.user.strip() or len(args.user) > 100:
        raise InputError(f"`USER` must be a non-empty name of at most 100 characters (got {args.user!r})")
    db = _open_db(args)
    try:
        token_id, token = add_token(db, args.user.strip(), args.admin, args.expires)
    finally:
        db.close()
    print(token, flush=True)
    until = f", valid until {_utc(time.time() + args.expires)}" if args.expires else ""
    print(f"token {token_id} for {args.user}{' (admin)' if args.admin else ''}{until}; it is shown only now",
          file=sys.stderr)
    return 0


def _token_revoke(args) -> int:
    db = _open_db(args)
    try:
        n = db.revoke_tokens(args.which)
    finally:
        db.close()
    if not n:
        raise InputError(f"`USER_OR_ID`: no active token of {args.which!r}")
    print(f"revoked {n} token(s)", file=sys.stderr)
    return 0


def _utc(t: float) -> str:
    import datetime as dt

    return dt.datetime.fromtimestamp(t, dt.UTC).isoformat(timespec="seconds")


def _token_list(args) -> int:
    db = _open_db(args)
    try:
        rows = db.all_tokens()
    finally:
        db.close()
    now = time.time()
    for r in rows:
        expired = r["expires"] is not None and r["expires"] <= now
        state = "revoked" if r["revoked"] else "expired" if expired else "active"
        until = f"  expires {_utc(r['expires'])}" if r["expires"] is not None else ""
        print(f"{r['id']}  {r['user']:<20} {'admin' if r['admin'] else 'user ':<5}  {state:<7}  "
              f"created {_utc(r['created'])}{until}")
    return 0


def _serve(args) -> int:
    if getattr(args, "serve_command", None):
        return 2
    from sweep.service.config import ServiceConfig, check_local, is_loopback

    state = _state_dir(args.state).resolve()
    _private_state(state)
    check_local(state)
    if args.scheduler is None and args.workers == 0:
        raise InputError("`--workers` must be at least 1 for the embedded cluster")
    if (args.tls_cert is None) != (args.tls_key is None):
        raise InputError("`--tls-cert` and `--tls-key` go together (the certificate and its private key)")
    for name, path in (("--tls-cert", args.tls_cert), ("--tls-key", args.tls_key)):
        if path is not None and not os.access(path, os.R_OK):
            raise InputError(f"`{name}`: cannot read {path!r}")
    if not is_loopback(args.host) and args.tls_cert is None and not args.behind_tls_proxy:
        raise InputError(f"`--host`: refusing to serve {args.host!r} over plain HTTP (tokens would cross the "
                         f"network in clear); give `--tls-cert FILE --tls-key FILE`, or `--behind-tls-proxy` if a "
                         f"TLS-terminating proxy is in front")
    config = ServiceConfig(state_dir=state, host=args.host, port=args.port, scheduler=args.scheduler,
                           workers=args.workers, max_running=args.max_running, user_max_queued=args.user_max_queued,
                           user_max_running=args.user_max_running, max_points=args.max_points,
                           max_cells=args.max_cells, max_body_bytes=args.max_body_bytes,
                           cancel_timeout=args.cancel_timeout,
                           atlas_root=Path(args.atlas_dir).resolve() if args.atlas_dir else None,
                           max_connections=args.max_connections, header_timeout=args.header_timeout,
                           body_timeout=args.body_timeout, handshake_timeout=args.handshake_timeout,
                           tls_cert=Path(args.tls_cert).resolve() if args.tls_cert else None,
                           tls_key=Path(args.tls_key).resolve() if args.tls_key else None,
                           behind_tls_proxy=args.behind_tls_proxy, log_max_bytes=args.log_max_bytes,
                           rate_limit=args.rate_limit, rate_burst=args.rate_burst,
                           user_max_polls=args.user_max_polls, worker_nice=args.worker_nice)
    db = _open_db(args)
    try:
        has_tokens = db.has_tokens()
    finally:
        db.close()
    if not is_loopback(args.host) and not has_tokens:
        raise InputError(f"`--host`: refusing to bind {args.host!r} while no token exists (anyone could submit); "
                         f"add one with `sweep serve token add USER --state {os.fspath(state)}`")
    lock = open(state / "service.lock", "w")  # noqa: SIM115 (held for the life of the process)
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise InputError(f"`--state`: another `sweep serve` is running on {os.fspath(state)!r}") from None
    _logging(config, args.log_level)
    from sweep.runner import BLAS_ENV

    for k, v in BLAS_ENV.items():
        os.environ.setdefault(k, v)
    # the bookkeeping threads (template, scans, commits) are pure Python: with the default 5 ms GIL switch
    # interval every socket read of the event loop waits up to 5 ms for the GIL while one of them runs
    # (measured: p99 of 100 concurrent polls 365 ms at 5 ms, 107 ms at 0.5 ms, 32 ms at 0.1 ms)
    sys.setswitchinterval(float(os.environ.get("SWEEP_SERVE_SWITCH_INTERVAL", "0.0001")))

    from sweep.service.app import create_app

    if not has_tokens:
        logging.getLogger("sweep.service").warning("no token exists: the service is open to local users "
                                                   "(add one with `sweep serve token add USER`)")
    from sweep.service.guard import Guard, Limits, raise_fd_limit, serve

    # the connection cap must stay under the open-file limit, with room for the database, the atlases, the
    # dask client's sockets
    fds = raise_fd_limit()
    max_connections = max(1, min(config.max_connections, fds - 256))
    app = create_app(config)
    rate_limited = app.state.rate_limited(app)
    limits = Limits(header_timeout=config.header_timeout, max_header_bytes=config.max_header_bytes,
                    max_request_line=config.max_request_line, max_connections=max_connections,
                    body_timeout=config.body_timeout, handshake_timeout=config.handshake_timeout,
                    rate_limit=rate_limited, stream_refusal=app.state.stream_refusal)

    def open_mode() -> bool:
        return not app.state.db.has_tokens(ever=True)

    tls = {"ssl_certfile": os.fspath(config.tls_cert), "ssl_keyfile": os.fspath(config.tls_key)} \
        if config.tls_cert else {}
    # every request meets the front door's checks and the request-rate limit (in the protocol for a request
    # without a body, with the cap on a user's event streams, else as the ASGI layer after the guard), then
    # the application
    serve(Guard(rate_limited, args.host, args.port, open_mode), limits, host=args.host,
          port=args.port, workers=1, log_level=args.log_level, timeout_graceful_shutdown=5, log_config=None,
          lifespan="on", access_log=args.access_log, timeout_keep_alive=config.keep_alive_timeout,
          server_header=False, **tls)
    return 0


def _logging(config, level: str) -> None:
    import distributed  # noqa: F401 (its import configures its loggers; quieten them after it)

    from sweep.service.guard import log_handler, short_formatter

    root = logging.getLogger()
    root.setLevel(level.upper())
    stderr = logging.StreamHandler(sys.stderr)
    stderr.setFormatter(short_formatter())
    for handler in (stderr, log_handler(config.log_path, config.log_max_bytes)):  # rotated, mode 0600
        root.addHandler(handler)
    for noisy in ("distributed", "tornado", "bokeh"):
        logging.getLogger(noisy).setLevel(logging.WARNING)


# ---------------------------------------------------------------- the clients
def _client(args):
    from sweep.service.client import ServiceClient, resolve_server, resolve_token

    return ServiceClient(resolve_server(args.server), resolve_token(args.token_file))


def _client_error(exc) -> int:
    print(f"error: {exc}", file=sys.stderr)
    return 2 if exc.status in (400, 413, 415, 422) else 1


def _submit(args) -> int:
    from sweep.service.client import ServiceError

    if args.lines and not args.watch:
        raise InputError("`--lines` goes with `--watch` (it chooses how the campaign is followed)")
    add = _grow_values(args)  # bad values: exit 2 before the service is asked
    with _client(args) as c:
        try:
            if args.grows is None:
                camp = c.submit(Path(args.spec), priority=args.priority, idempotency_key=args.idempotency_key)
            else:
                camp = _submit_growth(c, args, add)
        except ServiceError as exc:
            return _client_error(exc)
        if args.json:
            print(json.dumps(camp), flush=True)
        else:
            print(camp["id"], flush=True)  # before the stderr line, also when both go to one pipe or file
            follow = "" if args.watch else f"; follow it with `sweep watch {camp['id']}`"
            print(f"submitted {camp['id']} ({camp['state']}, {camp['progress']['points_total']:,} points){follow}",
                  file=sys.stderr, flush=True)
        if not args.watch:
            return 0
        return _follow(c, args, camp)


_GROW_AXES = ("branch", "gamma", "h", "c1", "omega")


def _grow_values(args) -> dict[str, list[float]]:
    """The checked ``--AXIS`` values of ``sweep submit`` (only with ``--grows``), or InputError (exit 2)."""
    from sweep.cli.extend import parse_values

    add = {axis: parse_values(axis, getattr(args, axis)) for axis in _GROW_AXES if getattr(args, axis) is not None}
    if args.grows is None and add:
        raise InputError(f"`--{next(iter(add))}` adds values to the grid of a campaign: give the campaign with "
                         f"`--grows ID`")
    if args.grows is None and args.spec is None:
        raise InputError("`SPEC`: give a campaign spec (.toml or .json), or `--grows ID` with the values to add")
    return add


def _submit_growth(c, args, add: dict[str, list[float]]) -> dict:
    """``sweep submit --grows ID``: the campaign's spec grown by SPEC and the values (checked here, as
    ``sweep extend`` checks them: exit 2 naming the fields), sent as JSON to ``POST /campaigns?grows=ID``."""
    from sweep.extend import grown_spec
    from sweep.spec import load_spec, parse_spec

    target = load_spec(args.spec) if args.spec else None
    parent = parse_spec(c.request("GET", f"/campaigns/{args.grows}")["spec"])
    grown = grown_spec(parent, target, add)
    if grown.shape == parent.shape:
        raise InputError(f"`--grows`: nothing to add to the grid of campaign {args.grows} (give new values with "
                         f"--gamma, --h, --c1, --omega, --branch or a SPEC of the grown grid)")
    body = grown.to_json_dict()
    body["run"].pop("store", None)  # the service names the grown atlas itself
    headers = {"Idempotency-Key": args.idempotency_key} if args.idempotency_key else {}
    return c.request("POST", "/campaigns", json=body, headers=headers,
                     params={"priority": args.priority, "grows": args.grows})


def _campaigns(args) -> int:
    from sweep.service.client import ServiceError

    items, cursor = [], None
    with _client(args) as c:
        try:
            while True:
                params = {"limit": 200, **({"state": args.state} if args.state else {}),
                          **({"cursor": cursor} if cursor else {})}
                page = c.request("GET", "/campaigns", params=params)
                items += page["items"]
                cursor = page["next_cursor"]
                if not cursor:
                    break
        except ServiceError as exc:
            return _client_error(exc)
    if args.json:
        print(json.dumps(items))
        return 0
    print(f"{'id':<16} {'owner':<12} {'state':<11} {'prio':>4} {'done':>7} {'points':>10}  created")
    for it in items:
        p = it["progress"]
        print(f"{it['id']:<16} {it['owner']:<12} {it['state']:<11} {it['priority']:>4} {p['fraction']:>7.1%} "
              f"{p['points_total']:>10,}  {it['created'][:19]}")
    return 0


def _watch(args) -> int:
    from sweep.service.client import ServiceError

    with _client(args) as c:
        try:
            camp = c.request("GET", f"/campaigns/{args.id}")
        except ServiceError as exc:
            return _client_error(exc)
        return _follow(c, args, camp, from_start=args.from_start)


def _follow(c, args, camp: dict, *, from_start: bool = False) -> int:
    """Follow a campaign (``sweep watch``, ``sweep submit --watch``): a bar on a terminal, else one line per
    change, both on stderr (``--json``: the events on stdout). A late watch starts at the campaign's current
    progress (``camp``, as the service returned it) and follows only the events after it; ``from_start``
    replays the history. Whatever was printed before comes first (stdout is flushed before the first line)."""
    from sweep.service.client import ServiceError, WatchProgress

    cid = camp["id"]
    progress = WatchProgress.from_start(camp) if from_start else WatchProgress.from_campaign(camp)
    view = None if args.json else _LineView(cid) if args.lines or not sys.stderr.isatty() else _BarView(cid)
    sys.stdout.flush()
    try:
        if view is not None:
            view.show(progress)
        for event in c.stream_events(cid, after=0 if from_start else camp["seq"]):
            changed = progress.apply(event)
            if args.json:
                print(json.dumps(event), flush=True)
            elif changed or isinstance(view, _BarView):
                view.show(progress)
    except ServiceError as exc:
        return _client_error(exc)
    finally:
        if view is not None:
            view.close()
    if not isinstance(view, _LineView):  # the line mode's last line says it already
        print(f"{cid}: {progress.state}", file=sys.stderr, flush=True)
    return 0 if progress.state == "succeeded" else 1


class _LineView:
    """The line mode of ``sweep watch``: one flushed line on stderr per change."""

    def __init__(self, cid: str):
        self.cid = cid

    def show(self, progress) -> None:
        print(progress.line(self.cid), file=sys.stderr, flush=True)

    def close(self) -> None:
        pass


class _BarView:
    """The bar of ``sweep watch`` (tqdm on stderr): the service's counts, state, rate and ETA, nothing of tqdm's
    own rate (that would come from when the events arrive, not from the run)."""

    def __init__(self, cid: str):
        self.cid, self.bar = cid, None

    def show(self, progress) -> None:
        from tqdm import tqdm

        if self.bar is None:
            sys.stdout.flush()  # what was printed before the bar comes before it
            self.bar = tqdm(total=progress.points_total, initial=progress.points_done, unit="pt", desc=self.cid,
                            file=sys.stderr, dynamic_ncols=True, postfix=progress.describe(),
                            bar_format="{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt}{postfix}")
        self.bar.total = progress.points_total
        self.bar.n = progress.points_done
        self.bar.set_postfix_str(progress.describe(), refresh=False)
        self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _request(args, method: str, path: str, done: str, **kw) -> int:
    """One request of a client subcommand: the campaign as JSON with --json, else one line on stderr."""
    from sweep.service.client import ServiceError

    with _client(args) as c:
        try:
            camp = c.request(method, path, **kw)
        except ServiceError as exc:
            return _client_error(exc)
    if args.json:
        print(json.dumps(camp))
    else:
        print(f"{camp['id']}: {done} ({camp['state']}, priority {camp['priority']})", file=sys.stderr)
    return 0


def _cancel(args) -> int:
    return _request(args, "POST", f"/campaigns/{args.id}/cancel", "cancel requested")


def _resubmit(args) -> int:
    return _request(args, "POST", f"/campaigns/{args.id}/resubmit", "resubmitted",
                    params={"retry_failed": "true"} if args.retry_failed else None)


def _priority(args) -> int:
    if args.priority > 100:
        raise InputError(f"`PRIORITY` must be from -100 to 100 (got {args.priority})")
    return _request(args, "PATCH", f"/campaigns/{args.id}", f"priority set to {args.priority}",
                    json={"priority": args.priority})


def _open(args) -> int:
    from sweep.service.atlas_http import atlas_url, open_remote_atlas
    from sweep.service.client import ServiceError, resolve_server

    try:
        ds = open_remote_atlas(args.id, server=args.server, token_file=args.token_file)
    except ServiceError as exc:
        return _client_error(exc)
    url = atlas_url(resolve_server(args.server), args.id)
    if args.json:
        print(json.dumps({"url": url, "dims": dict(ds.sizes), "data_vars": sorted(ds.data_vars)}))
    else:
        print(ds)
        print(f"\nin Python: sweep.open_atlas({args.id!r}, server={resolve_server(args.server)!r})", file=sys.stderr)
    return 0


def _fetch(args) -> int:
    from sweep.service.atlas_http import fetch_atlas
    from sweep.service.client import ServiceError

    try:
        res = fetch_atlas(args.id, args.output, server=args.server, token_file=args.token_file,
                          progress=not args.no_progress and sys.stderr.isatty())
    except ServiceError as exc:
        return _client_error(exc)
    if args.json:
        print(json.dumps(res))
    else:
        note = "" if res["complete"] else " (the campaign has not finished: run again later for the rest)"
        print(f"{args.output}: {res['fetched']} of {res['files']} files fetched ({res['bytes']:,} bytes), "
              f"{res['skipped']} already there and verified{note}", file=sys.stderr)
    return 0

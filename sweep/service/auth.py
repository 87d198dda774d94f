"""Bearer tokens: generated once, shown once, stored as SHA-256 hashes, compared in constant time.

A token is ``swp_`` + 32 random bytes (urlsafe base64): too much entropy to guess, so a fast hash is
enough and no salt is needed. The service compares the hash of the presented token with every active
token's hash by :func:`hmac.compare_digest`, so the time taken does not depend on how much matched.
A token may carry an expiry (``sweep serve token add USER --expires 30d``); past it, it is refused (401)
with a message that names the token's id, never the token.

While no token was ever added, the service runs open on a loopback address (every request is the admin
user ``local``); it refuses a non-loopback bind until a token has been added.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import time
from dataclasses import dataclass

from sweep.service.db import Database

__all__ = ["User", "new_token", "hash_token", "authenticate", "add_token", "LOCAL_USER", "AuthError"]

PREFIX = "swp_"


@dataclass(frozen=True)
class User:
    name: str
    admin: bool = False


LOCAL_USER = User("local", admin=True)


class AuthError(Exception):
    """Missing, malformed, wrong or revoked credentials (HTTP 401). The message never holds the token."""


def new_token() -> str:
    return PREFIX + secrets.token_urlsafe(32)


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def add_token(db: Database, user: str, admin: bool = False, expires_in: float | None = None) -> tuple[str, str]:
    """Create a token for ``user``, valid for ``expires_in`` seconds (None: until revoked); returns
    (token id, token). Only the hash is stored."""
    token = new_token()
    token_id = "tok_" + secrets.token_hex(4)
    db.add_token(token_id, user, hash_token(token), admin, None if expires_in is None else time.time() + expires_in)
    return token_id, token


def authenticate(db: Database, authorization: str | None) -> User:
    """The user of an ``Authorization`` header value, or :class:`AuthError`."""
    tokens = db.active_tokens()
    if not tokens and not db.has_tokens(ever=True):
        return LOCAL_USER
    if not authorization:
        raise AuthError("missing `Authorization` header (expected `Authorization: Bearer <token>`)")
    scheme, _, credentials = authorization.strip().partition(" ")
    if scheme.lower() != "bearer" or not credentials.strip():
        raise AuthError("the `Authorization` header must use the Bearer scheme (`Authorization: Bearer <token>`)")
    presented = hash_token(credentials.strip())
    found = None
    for row in tokens:  # every comparison is made: no early exit
        if hmac.compare_digest(row["hash"], presented):
            found = row
    if found is None:
        raise AuthError("invalid or revoked token")
    if found["expires"] is not None and found["expires"] <= time.time():
        raise AuthError(f"token {found['id']} expired at {_utc(found['expires'])} (ask for a new one: "
                        f"`sweep serve token add`)")
    return User(found["user"], bool(found["admin"]))


def _utc(t: float) -> str:
    import datetime as dt

    return dt.datetime.fromtimestamp(t, dt.UTC).isoformat(timespec="seconds")

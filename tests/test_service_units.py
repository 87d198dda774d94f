"""Pieces of the service without a server: fair-share order, tokens, event numbering, spec field names, binds."""

from __future__ import annotations

import sqlite3

import pytest

from sweep.service.auth import LOCAL_USER, AuthError, add_token, authenticate, hash_token
from sweep.service.config import check_local, filesystem_type, is_loopback
from sweep.service.db import Database
from sweep.service.dispatcher import fair_order


def rows(*specs):
    return [{"id": f"{o}{n}", "owner": o, "priority": p, "number": n} for o, p, n in specs]


def test_fair_order_round_robins_users_and_orders_by_priority_within_a_user():
    queued = rows(("a", 0, 1), ("a", 0, 2), ("a", 5, 3), ("b", 0, 4), ("c", 0, 5), ("b", 0, 6))
    order = [r["id"] for r in fair_order(queued, {})]
    assert order == ["a3", "b4", "c5", "a1", "b6", "a2"]
    # a user already running goes after the others; a user at the cap is skipped
    assert [r["id"] for r in fair_order(queued, {"a": 1})][:2] == ["b4", "c5"]
    assert "a3" not in [r["id"] for r in fair_order(queued, {"a": 1}, user_max_running=1)]
    assert [r["id"] for r in fair_order(queued, {}, user_max_running=1)] == ["a3", "b4", "c5"]
    assert fair_order([], {}) == []


def test_tokens_are_stored_hashed_and_checked(tmp_path):
    db = Database(tmp_path / "s.sqlite")
    assert authenticate(db, None) == LOCAL_USER  # open while no token was ever added
    token_id, token = add_token(db, "alice")
    _, admin_token = add_token(db, "root", admin=True)
    raw = sqlite3.connect(tmp_path / "s.sqlite").execute("SELECT hash FROM tokens").fetchall()
    assert all(token not in h for (h,) in raw) and (hash_token(token),) in raw
    assert authenticate(db, f"Bearer {token}").name == "alice"
    assert authenticate(db, f"bearer  {admin_token} ").admin
    for header in (None, "", "Bearer", f"Basic {token}", f"Bearer {token}x", token):
        with pytest.raises(AuthError) as exc:
            authenticate(db, header)
        assert token not in str(exc.value)
    db.revoke_tokens("alice")
    with pytest.raises(AuthError):
        authenticate(db, f"Bearer {token}")
    db.revoke_tokens("root")
    with pytest.raises(AuthError):  # all revoked: not open again
        authenticate(db, None)


def test_tokens_expire(tmp_path, monkeypatch):
    import time

    import sweep.service.auth as auth

    db = Database(tmp_path / "s.sqlite")
    token_id, token = add_token(db, "alice", expires_in=3600)
    _, forever = add_token(db, "bob")
    assert authenticate(db, f"Bearer {token}").name == "alice"
    now = time.time()
    monkeypatch.setattr(auth.time, "time", lambda: now + 3601)  # an hour and a second later
    with pytest.raises(AuthError, match=f"token {token_id} expired") as exc:
        authenticate(db, f"Bearer {token}")
    assert token not in str(exc.value)
    assert authenticate(db, f"Bearer {forever}").name == "bob"


def test_a_state_file_of_schema_1_is_migrated(tmp_path):
    path = tmp_path / "s.sqlite"
    old = sqlite3.connect(path)
    old.executescript("""
        CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
        INSERT INTO meta VALUES ('schema_version', '1');
        CREATE TABLE tokens (id TEXT PRIMARY KEY, user TEXT NOT NULL, hash TEXT NOT NULL UNIQUE,
                             admin INTEGER NOT NULL DEFAULT 0, created REAL NOT NULL, revoked REAL);""")
    old.execute("INSERT INTO tokens VALUES ('tok_1', 'alice', ?, 0, 0.0, NULL)", (hash_token("swp_old"),))
    old.commit()
    old.close()
    db = Database(path)
    assert authenticate(db, "Bearer swp_old").name == "alice"  # an old token still works, without expiry
    assert db.one("SELECT value FROM meta WHERE key = 'schema_version'")["value"] == "2"
    db.conn.execute("UPDATE meta SET value = '99' WHERE key = 'schema_version'")
    db.close()
    with pytest.raises(RuntimeError, match="newer than this sweep"):
        Database(path)


def test_event_numbers_have_no_gaps_across_reopen(tmp_path):
    db = Database(tmp_path / "s.sqlite")
    with db.transaction() as c:
        db.insert_campaign(c, {"id": "c1", "owner": "a", "priority": 0, "spec_json": "{}", "spec_hash": "h",
                               "store": "x"})
    db.set_state("c1", "running")
    with pytest.raises(RuntimeError), db.transaction() as c:  # a failed transaction takes no number
        db.append_event(c, "c1", "unit", {})
        raise RuntimeError
    db.close()
    db = Database(tmp_path / "s.sqlite")
    db.update("c1", ("unit", {"n": 1}), units_done=1)
    db.set_state("c1", "succeeded")
    assert [e["seq"] for e in db.events("c1")] == [1, 2, 3, 4]
    assert db.campaign("c1")["last_seq"] == 4 and db.campaign("c1")["finished"] is not None
    assert db.conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert db.conn.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL


def test_binds_and_filesystems(tmp_path, monkeypatch):
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("10.1.2.3") and not is_loopback("example.org")
    assert filesystem_type(tmp_path) is not None
    check_local(tmp_path)
    import sweep.service.config as config

    monkeypatch.setattr(config, "filesystem_type", lambda path: "nfs4")
    from sweep.errors import InputError

    with pytest.raises(InputError, match="network file system"):
        config.check_local(tmp_path)

"""`sweep watch` against a real `sweep serve`: a late watch starts at the campaign's progress and never moves back.

Issue 17: a watch attached to a campaign that was already half done replayed every past event (the bar jumped
to 100 %, restarted at 0 % and showed negative rates), and the "submitted" line of `sweep submit` came after the
bar. Here a campaign is run to about half, cancelled, held in the queue behind another one (``--max-running 1``)
and resubmitted; `sweep watch` attaches while it is queued, half done, and its line-mode output (stderr is a
pipe, not a terminal) is read line by line. Another campaign is submitted with `sweep submit --watch` (its
stdout and stderr in one pipe: the id, the "submitted" line, then the watch's lines, in that order) while a
second `sweep watch` attaches to it once units have committed. Every step is gated on events or on the
watch's own output, never on sleeps. The same replay on a pseudo-terminal draws the bar. The first tests check
:class:`sweep.service.client.WatchProgress` (what is shown, event by event) without a service.

The service computes on an external dask cluster (one single-threaded worker at nice 0) rather than its
embedded one: the embedded workers run at nice 10 in a lowered scheduling group, and on a machine shared with
other test runs they starve (at load 15, no unit of an 80-point campaign had committed after 5 min).
"""

from __future__ import annotations

import itertools
import json
import os
import queue
import re
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from sweep.service.client import WatchProgress
from tests.test_service_security_support import dask_cluster
from tests.test_service_support import (
    Service,
    add_token,
    child_env,
    events,
    tiny_spec,
    wait_state,
    wait_units,
)
from tests.unit_gate import UnitGate

LINE = re.compile(r"^(?P<id>c_\w+) (?P<done>\d+)/(?P<total>\d+) (?P<state>[a-z]+)"
                  r"(?:, (?P<rate>[\d,.]+) pt/s(?:, ETA [\d:]+)?)?$")


@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    state = tmp_path_factory.mktemp("watch-state")
    token = add_token(state, "alice")
    # holds only the campaigns a test gives an h of its own (HELD_*), and lets every other unit through
    gate = UnitGate(tmp_path_factory.mktemp("watch-gate"), hold=900, selective=True)
    with dask_cluster(tmp_path_factory.mktemp("watch-dask"), workers=1, env=gate.env()) as address:  # one unit
        service = Service(state, "--scheduler", address, "--max-running", "1", "--cancel-timeout", "60")  # at a time
        service.token, service.gate = token, gate
        try:
            service.start(timeout=300)  # slow on a loaded machine
            yield service
        finally:
            service.stop()


HELD_LATE, HELD_BLOCKER = 0.0617, 0.0619  # the drive amplitudes of the campaigns the unit gate holds


def slow_spec(cells: int, n_c1: int, h: float = 0.05) -> dict:
    """One unit of 10 points per c1 value and branch, one in flight at a time: a run of a few seconds."""
    spec = tiny_spec(cells=cells, c1={"start": 0.15, "stop": 0.75, "num": n_c1},
                     omega={"start": -0.1, "stop": 0.6, "num": 10}, h=[h])
    spec["run"].update(c1_per_unit=1, window=1)
    return spec


def parse(lines: list[str], cid: str) -> list[dict]:
    out = []
    for text in lines:
        m = LINE.match(text)
        assert m, f"not a line of the line mode: {text!r}"
        assert m["id"] == cid
        out.append({"done": int(m["done"]), "total": int(m["total"]), "state": m["state"],
                    "rate": float(m["rate"].replace(",", "")) if m["rate"] else None})
    return out


def cli_env(token: str) -> dict:
    """The environment of the CLI commands: stdout block-buffered in a pipe as a user's is (without
    ``PYTHONUNBUFFERED``), so that the order of the output across stdout and stderr is the program's."""
    env = child_env(SWEEP_TOKEN=token)
    env.pop("PYTHONUNBUFFERED", None)
    return env


def watch_cmd(svc, cid: str, *extra: str) -> list[str]:
    return [sys.executable, "-m", "sweep.cli", "watch", cid, "--server", svc.url, *extra]


class Lines:
    """The lines a command writes on one of its pipes (``stream``: ``"stdout"`` or ``"stderr"``), as they come."""

    def __init__(self, cmd: list[str], env: dict, stream: str = "stderr", merged: bool = False):
        pipes = {"stdout": subprocess.PIPE, "stderr": subprocess.STDOUT if merged else subprocess.PIPE} \
            if stream == "stdout" else {"stdout": subprocess.DEVNULL, "stderr": subprocess.PIPE}
        self.proc = subprocess.Popen(cmd, env=env, text=True, start_new_session=True, **pipes)
        self.queue: queue.Queue[str | None] = queue.Queue()
        self.got: list[str] = []
        threading.Thread(target=self._read, args=(getattr(self.proc, stream),), daemon=True).start()

    def _read(self, pipe) -> None:
        for text in pipe:
            self.queue.put(text.rstrip("\n"))
        self.queue.put(None)

    def next(self, timeout: float) -> str | None:
        """The next line (None: the pipe closed)."""
        text = self.queue.get(timeout=timeout)
        if text is not None:
            self.got.append(text)
        return text

    def rest(self, timeout: float) -> list[str]:
        """Every line until the command ends (each within ``timeout`` s of the one before), then its exit code
        must be 0; all the lines read."""
        while self.next(timeout) is not None:
            pass
        assert self.proc.wait(timeout=60) == 0, self.got
        return self.got

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)


def _unit(seq: int, done: int, total: int = 80, rate: float | None = 5.0) -> dict:
    data = {"unit": f"u{seq}", "points": 10, "failed": 0, "points_done": done, "points_total": total}
    if rate is not None:
        data["points_per_second"] = rate
    return {"seq": seq, "time": 1000.0 + seq, "type": "unit", "data": data}


def _campaign(state: str, done: int, total: int = 80, rate: float | None = None) -> dict:
    return {"state": state, "seq": 7, "progress": {"points_done": done, "points_total": total,
                                                   "points_per_second": rate}}


def test_watch_progress_starts_at_the_campaign_and_never_moves_back():
    p = WatchProgress.from_campaign(_campaign("running", 40, rate=4.0))
    assert p.key == (40, 80, "running") and p.points_per_second == 4.0 and p.eta_seconds == 10.0
    assert not p.apply(_unit(3, 20))  # an older count (a replayed event) changes nothing shown
    assert p.points_done == 40
    assert p.apply(_unit(8, 50, rate=2.5)) and p.key == (50, 80, "running")
    assert p.points_per_second == 2.5 and p.eta_seconds == 12.0  # the event's rate, not one from its time stamps
    assert p.describe() == "running, 2.5 pt/s, ETA 0:12"
    assert not p.apply(_unit(9, 50, rate=-3.0)) and p.points_per_second is None  # never a negative rate
    assert p.apply({"seq": 10, "type": "state", "data": {"state": "succeeded"}})
    assert p.key == (50, 80, "succeeded") and p.points_per_second is None and p.eta_seconds is None
    assert p.line("c_x") == "c_x 50/80 succeeded"


def test_watch_progress_of_a_queued_or_finished_campaign_shows_no_rate():
    # the service reports no rate outside a run; a stale value in the campaign is not shown either
    assert WatchProgress.from_campaign(_campaign("queued", 40, rate=9.0)).describe() == "queued"
    assert WatchProgress.from_campaign(_campaign("succeeded", 80)).line("c_x") == "c_x 80/80 succeeded"


def test_watch_progress_from_start_and_a_recount_at_a_new_run():
    p = WatchProgress.from_start(_campaign("succeeded", 80))
    assert p.key == (0, 80, "queued")
    assert not p.apply({"seq": 1, "type": "submitted", "data": {"state": "queued", "owner": "a"}})
    assert p.apply({"seq": 2, "type": "state", "data": {"state": "running", "run": 1}})
    assert p.apply(_unit(3, 10)) and p.apply(_unit(4, 20))
    assert not p.apply({"seq": 5, "type": "resubmit_requested", "data": {"retry_failed": True}})
    # the service recounts the atlas when a run starts: --retry-failed takes the failed points off again
    assert p.apply({"seq": 6, "type": "progress", "data": {"points_done": 15, "points_total": 80}})
    assert p.key == (15, 80, "running")
    assert p.apply(_unit(7, 80, rate=None)) and p.points_per_second is None  # an older service: no rate shown


def test_the_line_mode_examples_of_the_docs_are_what_it_prints():
    doc = (Path(__file__).resolve().parent.parent / "docs" / "service.md").read_text()
    running = WatchProgress(120, 180, "running", 4.2)  # 60 points left at 4.2 pt/s: 14.3 s
    for p in (running, WatchProgress(180, 180, "succeeded")):
        assert f"`{p.line('c_1a2b3c4d5e6f')}`" in doc, p.line("c_1a2b3c4d5e6f")
    assert LINE.match(running.line("c_1a2b3c4d5e6f"))


@pytest.mark.cluster
@pytest.mark.slow  # a service and three campaigns: about 30 s on an idle machine
def test_a_late_watch_starts_at_the_progress_and_never_moves_back(svc, tmp_path):
    env = cli_env(svc.token)
    gate = svc.gate
    gate.hold_h(HELD_LATE)
    with svc.client(svc.token) as alice:
        # submit through the CLI with stdout and stderr in one pipe: the id (stdout) comes first
        spec_file = tmp_path / "a.json"
        spec_file.write_text(json.dumps(slow_spec(cells=9, n_c1=4, h=HELD_LATE)))  # 8 units, 80 points
        r = subprocess.run([sys.executable, "-m", "sweep.cli", "submit", os.fspath(spec_file), "--server", svc.url],
                           env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=120)
        assert r.returncode == 0, r.stdout
        out = r.stdout.splitlines()
        assert len(out) == 2 and out[1].startswith(f"submitted {out[0]} "), out
        cid = out[0]

        # half of it through the gate one unit at a time, the fifth held, then cancelled: a campaign with a
        # history of events from 0 up to half, on however fast a machine
        let_through: set[str] = set()
        while len(let_through) < 4:
            new = gate.wait(lambda seen=frozenset(let_through): gate.started_h(HELD_LATE) - seen,
                            "the next unit to start")
            for name in new:
                gate.release(name)
            let_through |= new
        wait_units(alice, cid, 4, timeout=180)
        gate.wait(lambda: len(gate.started_h(HELD_LATE)) >= 5, "the fifth unit to start")
        assert alice.post(f"/campaigns/{cid}/cancel").status_code == 202
        camp = wait_state(alice, cid, ("cancelled", "succeeded"), timeout=120)
        assert camp["state"] == "cancelled", camp
        total, half = camp["progress"]["points_total"], camp["progress"]["points_done"]
        assert (half, total) == (40, 80), camp["progress"]

        # another campaign (held) takes the only running slot; the resubmitted one waits, half done
        gate.hold_h(HELD_BLOCKER)
        gate.release_h(HELD_LATE)  # the abandoned fifth unit goes on (it must not commit) and frees the worker
        blocker = alice.post("/campaigns", json=slow_spec(cells=11, n_c1=2, h=HELD_BLOCKER)).json()["id"]
        wait_state(alice, blocker, "running")
        assert alice.post(f"/campaigns/{cid}/resubmit").status_code == 202
        wait_state(alice, cid, "queued")
        at_attach = alice.get(f"/campaigns/{cid}").json()["progress"]["points_done"]
        assert at_attach == half

        watch = Lines(watch_cmd(svc, cid), env)
        try:
            assert watch.next(timeout=120) is not None, "the watch ended without a line"
            # the watch has attached: now let the campaign run
            assert alice.post(f"/campaigns/{blocker}/cancel").status_code == 202
            gate.release_h(HELD_BLOCKER)  # the blocker's abandoned unit goes on (it must not commit)
            got = watch.rest(timeout=300)
        finally:
            watch.kill()

    shown = parse(got, cid)
    assert shown[0]["done"] >= at_attach and shown[0]["state"] == "queued", got[0]
    done = [s["done"] for s in shown]
    assert done == sorted(done), f"the progress moved backwards: {done}"
    assert all(s["total"] == total for s in shown)
    assert shown[-1] == {"done": total, "total": total, "state": "succeeded", "rate": None}
    assert "running" in [s["state"] for s in shown], "the watch saw none of the run"
    assert len({tuple(s.items()) for s in shown}) == len(shown), "a line repeats without a change"
    # the rates shown are the ones the service reported in the unit events of this run, never computed here
    with svc.client(svc.token) as alice:
        evs = events(alice, cid)
    resubmitted = max(e["seq"] for e in evs if e["type"] == "resubmit_requested")
    run2 = [e["data"] for e in evs if e["type"] == "unit" and e["seq"] > resubmitted]
    assert [d["run_points"] for d in run2] == list(itertools.accumulate(d["points"] for d in run2))
    assert all(d["points_per_second"] > 0 for d in run2)
    reported = {f"{d['points_per_second']:,.1f}" for d in run2}
    rates = [s["rate"] for s in shown if s["rate"] is not None]
    assert rates, "no rate was shown while it ran"
    assert all(r > 0 for r in rates)
    assert {f"{r:,.1f}" for r in rates} <= reported

    # a watch of the finished campaign: one line, at its end, no replay
    late = subprocess.run(watch_cmd(svc, cid), env=env, capture_output=True, text=True, timeout=120)
    assert late.returncode == 0, late.stderr
    assert parse(late.stderr.splitlines(), cid) == [{"done": total, "total": total, "state": "succeeded",
                                                     "rate": None}]

    # --from-start replays the history on purpose: from 0, through the cancel, to the end
    replay = subprocess.run(watch_cmd(svc, cid, "--from-start"), env=env, capture_output=True, text=True,
                            timeout=120)
    assert replay.returncode == 0, replay.stderr
    history = parse(replay.stderr.splitlines(), cid)
    assert history[0] == {"done": 0, "total": total, "state": "queued", "rate": None}
    assert [s["state"] for s in history].count("cancelled") == 1
    assert history[-1]["state"] == "succeeded" and history[-1]["done"] == total
    assert [s["done"] for s in history] == sorted(s["done"] for s in history)
    assert all(s["rate"] is None or s["rate"] > 0 for s in history)

    # on a terminal, the same replay as a bar: its percentages only go up, to 100 %, and it shows no tqdm rate
    screen = _on_a_terminal(watch_cmd(svc, cid, "--from-start"), env)
    percents = [int(p) for p in re.findall(r"(\d+)%\|", screen)]
    assert percents and percents == sorted(percents) and percents[-1] == 100, screen[-2000:]
    assert "succeeded" in screen and "-" not in "".join(re.findall(r"[-\d.,]+pt/s", screen))
    assert "it/s" not in screen and "?" not in screen


def run_rates(evs: list[dict], after_seq: int = 0) -> set[str]:
    """The rates the service reported in the ``unit`` events after ``after_seq``, as the line mode prints them."""
    return {f"{e['data']['points_per_second']:,.1f}" for e in evs if e["type"] == "unit" and e["seq"] > after_seq}


def assert_follows(shown: list[dict], start: int, total: int) -> None:
    """What a watch must show: from at least ``start`` points, never back, never a negative rate, one line per
    change, and a last line at ``succeeded`` with every point done."""
    done = [s["done"] for s in shown]
    assert done[0] >= start, f"the watch started below the progress at attach ({start}): {done}"
    assert done == sorted(done), f"the progress moved backwards: {done}"
    assert all(s["total"] == total for s in shown)
    assert all(s["rate"] is None or s["rate"] > 0 for s in shown)
    assert len({tuple(s.items()) for s in shown}) == len(shown), "a line repeats without a change"
    assert shown[-1] == {"done": total, "total": total, "state": "succeeded", "rate": None}


@pytest.mark.cluster
def test_submit_watch_prints_in_order_and_a_watch_attached_mid_run_starts_at_its_progress(svc, tmp_path):
    env = cli_env(svc.token)
    spec_file = tmp_path / "b.json"
    spec_file.write_text(json.dumps(slow_spec(cells=10, n_c1=6)))  # 12 units, 120 points, a new atlas
    total = 120
    # stdout and stderr in one pipe: the order in which the two streams were written is the order read
    sub = Lines([sys.executable, "-m", "sweep.cli", "submit", os.fspath(spec_file), "--server", svc.url, "--watch"],
                env, stream="stdout", merged=True)
    late = None
    try:
        cid = sub.next(timeout=120)
        assert cid is not None and re.fullmatch(r"c_\w+", cid), sub.got
        with svc.client(svc.token) as alice:
            wait_units(alice, cid, 3, timeout=300)
            camp = alice.get(f"/campaigns/{cid}").json()
            at_attach = camp["progress"]["points_done"]
            assert at_attach >= 30
            late = Lines(watch_cmd(svc, cid), env)
            late_got = late.rest(timeout=300)
            got = sub.rest(timeout=300)
            evs = events(alice, cid)
    finally:
        sub.kill()
        if late is not None:
            late.kill()

    # sweep submit --watch: the id, then the "submitted" line (no hint to watch: it does), then the watch's lines
    # (the dispatcher may start it before the response is made: then it says running)
    assert got[0] == cid and re.fullmatch(rf"submitted {cid} \((queued|running), {total} points\)", got[1]), got
    shown = parse(got[2:], cid)
    assert shown[0] == {"done": 0, "total": total, "state": got[1].split("(")[1].split(",")[0], "rate": None}, got
    assert_follows(shown, 0, total)
    assert "running" in [s["state"] for s in shown], "the watch saw none of the run"
    rates = [s["rate"] for s in shown if s["rate"] is not None]
    assert rates and {f"{r:,.1f}" for r in rates} <= run_rates(evs), "a rate that the service did not report"

    # the watch attached after 3 units: from the progress then (running, or already at the end), never back
    late_shown = parse(late_got, cid)
    assert_follows(late_shown, at_attach, total)
    assert late_shown[0]["state"] in ("running", "succeeded"), late_got
    # after its first line (the rate GET /campaigns/{id} reported), every rate is one of a unit event's
    assert {f"{s['rate']:,.1f}" for s in late_shown[1:] if s["rate"] is not None} <= run_rates(evs)


def _on_a_terminal(cmd: list[str], env: dict) -> str:
    """Run a command with its stderr on a pseudo-terminal; everything it wrote there."""
    import fcntl
    import pty
    import struct
    import termios

    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))  # a terminal has a size
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=slave, start_new_session=True)
    os.close(slave)
    chunks = []
    try:
        while True:
            try:
                data = os.read(master, 65536)
            except OSError:  # EIO: the terminal's other side closed (the command ended)
                break
            if not data:
                break
            chunks.append(data)
        assert proc.wait(timeout=120) == 0, b"".join(chunks)[-2000:]
    finally:
        os.close(master)
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    return b"".join(chunks).decode(errors="replace")

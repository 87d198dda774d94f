"""The service's embedded cluster (a scheduler and a worker process of its own): the workers run at a lower
priority, as processes and, under autogroup scheduling, as a session (else their nice value would not rank
them against the service at all); closing it leaves no process behind."""

from __future__ import annotations

import asyncio
import os
from pathlib import Path

import psutil
import pytest

from sweep.service.cluster import EmbeddedCluster

pytestmark = pytest.mark.cluster


def test_embedded_cluster_workers_are_niced_and_closed(tmp_path):
    base = os.getpriority(os.PRIO_PROCESS, 0)  # the runner may itself be niced: os.nice is relative to it
    cluster = EmbeddedCluster(tmp_path / "cluster", 2, worker_nice=7)

    async def body():
        from distributed import Client

        await cluster.start()
        async with Client(cluster.scheduler_address, asynchronous=True, security=cluster.security) as client:
            await client.wait_for_workers(2, timeout=180)
            return await client.run(lambda: (os.getpid(), os.getpriority(os.PRIO_PROCESS, 0),
                                              Path("/proc/self/autogroup").read_text()
                                              if Path("/proc/self/autogroup").exists() else None))

    try:
        seen = asyncio.run(body())
        assert len(seen) == 2
        procs = [psutil.Process(pid) for pid, _, _ in seen.values()] + [psutil.Process(p) for p in cluster.pids()]
        for _, nice, group in seen.values():
            assert nice == min(base + 7, 19)
            if group is not None:  # "/autogroup-123 nice 7"
                assert group.split()[-1] == "7", group
        assert os.getpriority(os.PRIO_PROCESS, 0) == base  # the caller is untouched
        sched = psutil.Process(cluster.scheduler.pid)
        assert sched.nice() == base and os.getsid(sched.pid) != os.getsid(0)
        assert cluster.alive()
    finally:
        cluster.close()
    assert not cluster.alive()
    gone, alive = psutil.wait_procs(procs, timeout=20)
    assert not alive, alive

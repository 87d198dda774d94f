"""Growing an atlas in object storage (a real S3-compatible server, moto, on 127.0.0.1): a crash in the middle of
the re-layout (no rename on S3: the switch is one PUT of the journal), then `sweep extend URL` finishes it, and the
atlas equals the grown grid's computed from scratch into a local path.
"""

from __future__ import annotations

import pytest

from sweep import extend
from sweep.runner import BLAS_ENV, run_campaign
from tests.conftest import importorskip_unless_ci, run_sweep
from tests.extend_support import assert_same_atlas, base_spec, grown_dict

pytestmark = [pytest.mark.cluster, pytest.mark.slow]

importorskip_unless_ci("s3fs")
importorskip_unless_ci("moto")

from tests.test_campaign_s3 import BUCKET, s3  # noqa: E402,F401,F811  (the moto server fixture)
from tests.test_extend import CRASH_ADD, Crash  # noqa: E402


def test_an_atlas_in_s3_grown_with_a_crash_mid_relayout_equals_scratch(s3, tmp_path, monkeypatch):  # noqa: F811
    from distributed import Client, LocalCluster

    url = f"s3://{BUCKET}/grow.zarr"
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                      env=dict(BLAS_ENV)) as cluster, Client(cluster) as client:
        run_campaign(base_spec(url), client=client, progress=False, say=None)
        run_campaign(grown_dict(tmp_path / "scratch.zarr", CRASH_ADD), client=client, progress=False, say=None)
    grown = extend.check_extension(url, add=CRASH_ADD)
    steps = {"apply": 0}
    step = extend._step

    def crash_in_apply(phase):
        step(phase)
        steps[phase] = steps.get(phase, 0) + 1
        if phase == "apply" and steps["apply"] == 3:  # obsolete chunks deleted, half the staged data copied
            raise Crash("killed mid-relayout")

    with monkeypatch.context() as m:
        m.setattr(extend, "_step", crash_in_apply)
        with pytest.raises(Crash):
            extend.relayout(url, grown)
    journal = extend.read_journal(url)
    assert journal is not None and journal["phase"] == "switched"
    proc = run_sweep("extend", url, "--workers", "2", "--dashboard", "none", "--no-progress")
    assert proc.returncode == 0, proc.stderr
    assert "finishing the interrupted extension" in proc.stderr
    assert extend.read_journal(url) is None and not s3.find(f"{BUCKET}/grow.zarr/{extend.STAGE_DIR}")
    assert_same_atlas(url, tmp_path / "scratch.zarr")

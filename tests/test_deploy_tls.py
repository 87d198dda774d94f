"""A TLS-only scheduler and worker on 127.0.0.1, certificates made here: a campaign runs; no certificate, no entry."""

from __future__ import annotations

import datetime
import ipaddress
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import _scheduler_address, importorskip_unless_ci, wait_for

pytestmark = [pytest.mark.cluster]

crypto = importorskip_unless_ci("cryptography")


def _make_certs(folder: Path) -> dict[str, Path]:
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    now = datetime.datetime.now(datetime.UTC)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "sweep-test-ca")])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
          .not_valid_after(now + datetime.timedelta(days=1))
          .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
          .sign(ca_key, hashes.SHA256()))
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "sweep")]))
            .issuer_name(ca_name).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=1))
            .add_extension(x509.SubjectAlternativeName([x509.DNSName("localhost"),
                                                        x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
                           critical=False)
            .sign(ca_key, hashes.SHA256()))
    paths = {"ca": folder / "ca.pem", "cert": folder / "sweep.pem", "key": folder / "sweep.key"}
    paths["ca"].write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    paths["cert"].write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    paths["key"].write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                               serialization.NoEncryption()))
    paths["key"].chmod(0o600)
    return paths


def _tls_config(folder: Path, certs: dict[str, Path]) -> Path:
    """The shipped deploy/tls/dask-tls.yaml with the file names made absolute."""
    import yaml

    shipped = Path(__file__).resolve().parents[1] / "deploy" / "tls" / "dask-tls.yaml"
    cfg = yaml.safe_load(shipped.read_text())
    tls = cfg["distributed"]["comm"]["tls"]
    tls["ca-file"] = str(certs["ca"])
    for role in ("scheduler", "worker", "client"):
        tls[role] = {"cert": str(certs["cert"]), "key": str(certs["key"])}
    conf = folder / "dask-config"
    conf.mkdir()
    (conf / "dask-tls.yaml").write_text(yaml.safe_dump(cfg))
    return conf


SPEC = """
[lattice]
cells = 8
[grid]
omega = {{start = 0.0, stop = 0.4, num = 6}}
c1 = [0.3, 0.5]
h = [0.05]
gamma = [0.04]
branch = [1]
[run]
store = "{store}"
c1_per_unit = 1
"""


@pytest.fixture
def tls_cluster(tmp_path):
    certs = _make_certs(tmp_path)
    conf = _tls_config(tmp_path, certs)
    env = {**os.environ, "DASK_CONFIG": str(conf), "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    # the scheduler binds port 0 and writes the address it got into its scheduler file: no probe-then-bind race
    sched_file = tmp_path / "scheduler.json"
    procs = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--protocol", "tls",
                               "--host", "127.0.0.1", "--port", "0", "--dashboard-address", ":0",
                               "--scheduler-file", str(sched_file)],
                              env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    address = wait_for(lambda: _scheduler_address(sched_file) or procs[0].poll() is not None, timeout=60,
                       what="the TLS scheduler's address")
    assert procs[0].poll() is None, "the TLS scheduler exited"
    assert address.startswith("tls://127.0.0.1:"), address
    procs.append(subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1",
                                   "--host", "127.0.0.1", "--no-dashboard"],
                                  env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
    deadline = time.time() + 60
    check = (f"from distributed import Client; c = Client({address!r}, timeout=5); "
             "import sys; sys.exit(0 if c.scheduler_info()['workers'] else 1)")
    while time.time() < deadline:
        if subprocess.run([sys.executable, "-c", check], env=env, capture_output=True).returncode == 0:
            break
        time.sleep(1)
    else:
        pytest.fail("TLS scheduler and worker did not come up")
    yield address, env, tmp_path
    for p in procs:
        p.kill()
        p.wait(timeout=10)


def test_campaign_over_tls(tls_cluster):
    address, env, tmp = tls_cluster
    store = tmp / "tls.zarr"
    spec = tmp / "spec.toml"
    spec.write_text(SPEC.format(store=store.as_posix()))
    r = subprocess.run([sys.executable, "-m", "sweep.cli", "run", str(spec), "--scheduler", address, "--no-progress"],
                       env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    import xarray as xr

    from sweep.spec import load_spec
    from workers.unit import compute_unit

    ds = xr.open_zarr(store)
    ref = compute_unit(ds.omega.values, ds.c1.values, 0.05, 0.04, 1, cells=8,
                       spectrum=load_spec(spec).solver.spectrum)  # the spec's (the default) spectrum
    got = ds.sel(branch=1, gamma=0.04, h=0.05)
    assert np.array_equal(got.status.values, ref["status"])
    np.testing.assert_array_equal(got.power.values, ref["power"])
    np.testing.assert_array_equal(got.max_re_lambda.values, ref["max_re_lambda"])


def test_client_without_certificates_is_refused(tls_cluster):
    address, env, tmp = tls_cluster
    plain_env = {k: v for k, v in env.items() if k != "DASK_CONFIG"}
    # a plain-TCP connection to the TLS port, and a TLS client with no certificate
    # the refusal itself, not any non-zero exit (an ImportError or a typo would do too): the connection attempt
    # fails with the connection error of distributed, reported here as REFUSED and exit code 3
    for target in (address.replace("tls://", "tcp://"), address):
        code = ("import sys\nfrom distributed import Client\n"
                f"try:\n    Client({target!r}, timeout=5)\n"
                "except (OSError, TypeError) as exc:\n"
                "    print('REFUSED', type(exc).__name__, exc)\n    sys.exit(3)\n"
                "print('CONNECTED')\n")
        r = subprocess.run([sys.executable, "-c", code], env=plain_env, capture_output=True, text=True, timeout=120)
        assert r.returncode == 3 and r.stdout.startswith("REFUSED"), (target, r.stdout, r.stderr)
        if target.startswith("tls://"):  # no certificate: distributed refuses before any handshake
            assert "TLS" in r.stdout or "ssl" in r.stdout.lower(), r.stdout
    spec = tmp / "spec2.toml"
    store = tmp / "refused.zarr"
    spec.write_text(SPEC.format(store=store.as_posix()))
    r = subprocess.run([sys.executable, "-m", "sweep.cli", "run", str(spec), "--scheduler", address, "--no-progress"],
                       env=plain_env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 1, r.stderr
    assert "Traceback" not in r.stderr and "scheduler" in r.stderr
    errors = [line for line in r.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and address in errors[0] and "needs certificates" in errors[0], r.stderr
    assert not store.exists()  # refused before the store was touched
    # the same certificates given to the driver alone, with --tls-config, are let in
    r = subprocess.run([sys.executable, "-m", "sweep.cli", "run", str(spec), "--scheduler", address, "--no-progress",
                        "--tls-config", str(tmp / "dask-config" / "dask-tls.yaml")],
                       env=plain_env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "done: 2 units computed" in r.stderr

"""Issue 20, Dask's conventions in ``can-gateway fleet``: ``DASK_SCHEDULER_ADDRESS``, ``--threads-per-worker``,
``--memory-limit``, a local cluster on localhost only (``--listen``), one final progress line, a Ctrl-C without a
traceback from each worker, and a ``tls://`` scheduler with Dask's security settings (a self-signed certificate
made here with the ``openssl`` command, or ``cryptography`` when it is installed).

The fleet: one vehicle, one day, short constant-speed logs (``gateway.fleet.simfleet``); ``fleet replay`` (the
gateway alone, no analysis) keeps the runs short.
"""
from __future__ import annotations

import datetime as dt
import io
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from .test_fleet import CLI, DASK, _free_port, _run, _stop, _warm_numba_cache

PROGRESS = re.compile(r"^\[fleet\] (\d+)/(\d+) done .*$", re.M)


@pytest.fixture(scope="module")
def small_fleet(tmp_path_factory):
    from gateway.fleet.simfleet import make_fleet
    root = tmp_path_factory.mktemp("daskfleet")
    _warm_numba_cache(root)
    truth = make_fleet(root / "fleet", vehicles=("D1",), days=1, logs_per_day=3, duration=1.0, drift=None,
                       tooth=None, corrupt=None, seed=5)
    return root / "fleet", truth


def _listening(pids) -> set[str]:
    import psutil
    ips = set()
    for pid in pids:
        for c in psutil.Process(pid).net_connections(kind="inet"):
            if c.status == psutil.CONN_LISTEN:
                ips.add(c.laddr.ip)
    return ips


def test_the_local_cluster_and_its_dashboard_listen_on_localhost_only():
    import psutil

    from gateway.fleet.runner import dask_client
    with dask_client(workers=1) as client:
        assert "dashboard" in client.scheduler_info().get("services", {})
        me = psutil.Process()
        pids = [me.pid] + [c.pid for c in me.children(recursive=True)]
        ips = _listening(pids)
    assert ips == {"127.0.0.1"}, ips       # scheduler, dashboard, nanny, worker: none on 0.0.0.0


def test_threads_per_worker_and_memory_limit_reach_the_local_workers():
    from gateway.fleet.runner import dask_client
    with dask_client(workers=1, threads_per_worker=2, memory_limit="1GiB") as client:
        ws = list(client.scheduler_info()["workers"].values())
    assert [(w["nthreads"], w["memory_limit"]) for w in ws] == [(2, 2 ** 30)]


def test_the_final_progress_line_is_written_once():
    from gateway.fleet.runner import Progress, RunSummary
    s = RunSummary(total=2)
    buf = io.StringIO()
    p = Progress(s, stream=buf)
    s.done = 1
    p.update()
    s.done = 2
    p.update()             # within 5 s of the last line: not written
    p.update(final=True)   # written: it shows what the last line did not
    p.update(final=True)   # the same counts again: not written
    assert [m.group(1) for m in PROGRESS.finditer(buf.getvalue())] == ["1", "2"], buf.getvalue()


def test_cluster_options_are_user_errors_in_one_line(tmp_path):
    import dask
    from click.testing import CliRunner

    from gateway.cli import main
    (tmp_path / "V" / "2026-11-02").mkdir(parents=True)
    log = tmp_path / "V" / "2026-11-02" / "a.log"
    log.write_text("")
    out = str(tmp_path / "o")
    no_tls = {"distributed.comm.tls.ca-file": None, "distributed.comm.tls.client.cert": None,
              "distributed.comm.tls.client.key": None}
    cases = [
        ({}, ["--memory-limit", "lots"], "--memory-limit lots: expected bytes per worker"),
        ({}, ["--scheduler", "tcp://127.0.0.1:1", "--threads-per-worker", "2"], "not both"),
        ({}, ["--scheduler", "tcp://127.0.0.1:1", "--listen", "0.0.0.0"], "not both"),
        ({}, ["--listen", "192.0.2.1", "--workers", "1"], "--listen 192.0.2.1: cannot listen there"),   # TEST-NET-1
        ({"scheduler-address": "tcp://127.0.0.1:1"}, ["--workers", "2"], "DASK_SCHEDULER_ADDRESS"),
        (no_tls, ["--scheduler", "tls://127.0.0.1:1"], "TLS needs Dask's security settings"),
        ({"distributed.comm.tls.ca-file": str(tmp_path / "none.pem"),
          "distributed.comm.tls.client.cert": str(tmp_path / "none.pem")},
         ["--scheduler", "tls://127.0.0.1:1"], "TLS settings do not load"),
    ]
    for cfg, args, text in cases:
        for cmd in ("analyze", "replay"):
            with dask.config.set(cfg):
                r = CliRunner().invoke(main, ["fleet", cmd, str(log), "--out", out] + args)
            assert r.exit_code == 2 and text in r.output and "Traceback" not in r.output, (cmd, args, r.output)
            assert len(r.output.strip().splitlines()) == 1, r.output          # one line


def test_ctrl_c_on_a_terminal_stops_the_local_cluster_without_a_traceback(small_fleet, tmp_path):
    """A terminal's Ctrl-C is SIGINT to the whole foreground process group: here a new session stands for the
    terminal, and the signal goes to its group once the first log is stored."""
    root, truth = small_fleet
    out = tmp_path / "out"
    run = subprocess.Popen(CLI + ["fleet", "replay", str(root / "*" / "*" / "*.log"), "--out", str(out),
                                  "--workers", "2"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline and not list(out.glob("results/*/*.json")) and run.poll() is None:
        time.sleep(0.01)
    os.killpg(run.pid, signal.SIGINT)
    _, err = run.communicate(timeout=300)
    assert run.returncode == 130, err[-3000:]
    assert "[fleet] interrupted:" in err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err[-3000:]
    lines = PROGRESS.findall(err)
    assert len(lines) == len(set(lines)), err        # no progress line twice


# ---- a running scheduler: DASK_SCHEDULER_ADDRESS, tls:// ---------------------------------------------------

def _self_signed(tmp: Path) -> tuple[Path, Path]:
    """A certificate for 127.0.0.1 and its key, PEM: with ``cryptography`` if installed, else ``openssl``."""
    cert, key = tmp / "cert.pem", tmp / "key.pem"
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import rsa
        from cryptography.x509.oid import NameOID
    except ImportError:
        if not shutil.which("openssl"):
            pytest.skip("neither the cryptography package nor the openssl command to make a certificate")
        subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2", "-subj",
                        "/CN=fleet-test", "-keyout", str(key), "-out", str(cert)],
                       check=True, capture_output=True)
        return cert, key
    import ipaddress
    k = rsa.generate_private_key(public_exponent=65537, key_size=2048)
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "fleet-test")])
    now = dt.datetime.now(dt.timezone.utc)
    c = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(k.public_key())
         .serial_number(x509.random_serial_number()).not_valid_before(now - dt.timedelta(hours=1))
         .not_valid_after(now + dt.timedelta(days=2))
         .add_extension(x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]), False)
         .sign(k, hashes.SHA256()))
    cert.write_bytes(c.public_bytes(serialization.Encoding.PEM))
    key.write_bytes(k.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                    serialization.NoEncryption()))
    return cert, key


def _tls_env(cert: Path, key: Path) -> dict:
    """Dask's security settings for the client (``distributed.comm.tls.*``) as environment variables."""
    return {"DASK_DISTRIBUTED__COMM__TLS__CA_FILE": str(cert), "DASK_DISTRIBUTED__COMM__TLS__CLIENT__CERT": str(cert),
            "DASK_DISTRIBUTED__COMM__TLS__CLIENT__KEY": str(key)}


@pytest.fixture(scope="module")
def tls_cluster(tmp_path_factory, small_fleet):
    tmp = tmp_path_factory.mktemp("tls")
    cert, key = _self_signed(tmp)
    tls = ["--tls-ca-file", str(cert), "--tls-cert", str(cert), "--tls-key", str(key)]
    port = _free_port()
    address = f"tls://127.0.0.1:{port}"
    sched = subprocess.Popen([DASK, "scheduler", "--protocol", "tls", "--host", "127.0.0.1", "--port", str(port),
                              "--dashboard-address", f"127.0.0.1:{_free_port()}"] + tls,
                             stdout=(tmp / "scheduler.log").open("w"), stderr=subprocess.STDOUT)
    worker = subprocess.Popen([DASK, "worker", address, "--nthreads", "1", "--nworkers", "1", "--host", "127.0.0.1",
                               "--no-dashboard", "--memory-limit", "2GiB"] + tls,
                              stdout=(tmp / "worker.log").open("w"), stderr=subprocess.STDOUT)
    env = _tls_env(cert, key)
    try:
        import dask
        from distributed import Client
        with dask.config.set({"distributed.comm.tls.ca-file": str(cert),
                              "distributed.comm.tls.client.cert": str(cert),
                              "distributed.comm.tls.client.key": str(key)}):
            with Client(address, timeout="60s") as c:
                c.wait_for_workers(1, timeout=120)
        yield address, env
    finally:
        for p in (worker, sched):
            _stop(p)


def test_a_tls_scheduler_with_dask_security_settings(small_fleet, tls_cluster, tmp_path):
    root, truth = small_fleet
    address, tls = tls_cluster
    env = {k: v for k, v in os.environ.items() if not k.startswith("DASK_")}
    pattern = str(root / "*" / "*" / "*.log")
    # without the settings: one line, exit 2 (distributed itself would raise a TypeError from its connector)
    res = _run(["fleet", "replay", pattern, "--out", str(tmp_path / "b"), "--scheduler", address], env=env)
    assert res.returncode == 2 and "TLS needs Dask's security settings" in res.stderr, res.stderr[-3000:]
    assert "Traceback" not in res.stderr
    res = _run(["fleet", "replay", pattern, "--out", str(tmp_path / "a"), "--scheduler", address],
               env={**env, **tls})
    assert res.returncode == 0, res.stderr[-3000:]
    assert f"logs to do on {address} (1 worker," in res.stderr
    assert f"{len(truth.logs)} replayed now" in res.stdout


def test_dask_scheduler_address_is_the_default_scheduler(small_fleet, tls_cluster, tmp_path):
    root, truth = small_fleet
    address, tls = tls_cluster
    env = {k: v for k, v in os.environ.items() if not k.startswith("DASK_")}
    res = _run(["fleet", "replay", str(root / "*" / "*" / "*.log"), "--out", str(tmp_path / "c")],
               env={**env, **tls, "DASK_SCHEDULER_ADDRESS": address})
    assert res.returncode == 0, res.stderr[-3000:]
    assert f"logs to do on {address} " in res.stderr, res.stderr[-2000:]    # not a local cluster
    assert len(PROGRESS.findall(res.stderr)) == len(set(PROGRESS.findall(res.stderr)))


def test_cli_threads_memory_and_listen_on_the_local_cluster(small_fleet, tmp_path):
    root, truth = small_fleet
    res = _run(["fleet", "replay", str(root / "*" / "*" / "*.log"), "--out", str(tmp_path / "d"), "--workers", "1",
                "--threads-per-worker", "2", "--memory-limit", "1GiB", "--listen", "127.0.0.1"],
               env={k: v for k, v in os.environ.items() if not k.startswith("DASK_")})
    assert res.returncode == 0, res.stderr[-3000:]
    assert "(1 worker, 2 threads each, memory limit 1.00 GiB each)" in res.stderr, res.stderr[-2000:]
    assert "dashboard: http://127.0.0.1:" in res.stderr
    finals = [m.group(0) for m in PROGRESS.finditer(res.stderr) if m.group(1) == m.group(2)]
    assert len(finals) == 1, res.stderr                       # the final line once


if __name__ == "__main__":      # pragma: no cover
    sys.exit(pytest.main([__file__, "-v"]))

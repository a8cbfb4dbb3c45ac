"""Which schedulers `refscan reestimate` connects to: tls:// with the lab's certificates, tcp:// on loopback only;
a TLS scheduler admits no client without a certificate the lab's CA signed."""

import asyncio
import socket
import ssl

import numpy as np
import pytest

from app.acquisition.simulate import SimOptions, simulate_session
from app.methods.pipeline import estimate_session, estimation_config_from_dict
from app.quality.cluster_access import ClusterAccessError, cluster_access, is_loopback
from app.quality.cluster_config import ClusterConfig
from app.quality.reestimate import run_dask, session_paths
from app.session.store import Session
from estimation.core.rig import RigConfig

CONFIG = {"local": {"variant": "robust"}}


def tls_files(security, folder):
    """The CA, certificate and key of a distributed.Security.temporary(), written to PEM files."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = {"tls_ca_file": folder / "ca.pem", "tls_cert": folder / "cert.pem", "tls_key": folder / "key.pem"}
    paths["tls_ca_file"].write_text(security.tls_ca_file)
    paths["tls_cert"].write_text(security.tls_client_cert)
    paths["tls_key"].write_text(security.tls_client_key)
    return {k: str(v) for k, v in paths.items()}


@pytest.fixture(scope="module")
def tls_cluster(tmp_path_factory):
    """A LocalCluster on 127.0.0.1 speaking only mutual TLS (one worker process, no dashboard), and its files."""
    from distributed import LocalCluster, Security

    security = Security.temporary()
    files = tls_files(security, tmp_path_factory.mktemp("tls"))
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1", protocol="tls",
                      security=security, dashboard_address=None) as cluster:
        yield cluster, files


@pytest.mark.parametrize("address", ["tcp://10.1.2.3:8786", "tcp://192.168.1.20:8786", "tcp://[2001:db8::1]:8786"])
def test_a_tcp_scheduler_off_this_machine_is_refused_without_tls(address):
    with pytest.raises(ClusterAccessError, match="not a loopback address and no TLS is configured"):
        cluster_access(address, ClusterConfig())


@pytest.mark.parametrize("address", ["tcp://127.0.0.1:8786", "tcp://localhost:8786", "tcp://[::1]:8786",
                                     "tcp://127.0.0.2:8786"])
def test_a_tcp_scheduler_on_loopback_is_allowed_without_tls(address):
    assert cluster_access(address, ClusterConfig()).loopback


def test_a_name_that_does_not_resolve_is_not_loopback():
    assert not is_loopback("no-such-host.invalid")


def test_tls_without_the_certificates_is_refused():
    with pytest.raises(ClusterAccessError, match=r"tls:// needs the lab's CA, client certificate and key"):
        cluster_access("tls://10.1.2.3:8786", ClusterConfig())


def test_tcp_with_certificates_configured_is_refused(tmp_path):
    files = {k: str(tmp_path / k) for k in ("tls_ca_file", "tls_cert", "tls_key")}
    with pytest.raises(ClusterAccessError, match="use tls://|connect with tls://"):
        cluster_access("tcp://127.0.0.1:8786", ClusterConfig(**files))


def test_a_missing_certificate_file_is_named(tmp_path):
    for name in ("tls_ca_file", "tls_cert"):
        (tmp_path / name).write_text("x")
    files = {k: str(tmp_path / k) for k in ("tls_ca_file", "tls_cert", "tls_key")}
    with pytest.raises(ClusterAccessError, match=r"--tls-key \(cluster.tls_key\) .*tls_key: no such file"):
        cluster_access("tls://10.1.2.3:8786", ClusterConfig(**files))


@pytest.mark.parametrize("address", ["foo:8786", "ws://127.0.0.1:8786", "tcp://:8786", "tcp://127.0.0.1:port",
                                     "tcp://127.0.0.1:8786/path"])
def test_an_address_that_is_not_tcp_or_tls_host_port_is_refused(address):
    with pytest.raises(ClusterAccessError, match="scheduler"):
        cluster_access(address, ClusterConfig())


async def connect(address, security):
    """Connect a Dask client (on this event loop, no loop thread) and close it again."""
    from distributed import Client

    client = Client(address, security=security, asynchronous=True, timeout="10s")
    try:
        await client
    finally:
        await client.close()


@pytest.mark.parametrize("how, refusal, says", [
    ("no certificate", TypeError, "TLS expects a `ssl_context`"),
    ("plain tcp", OSError, None),
    ("another CA's certificate", OSError, "TLS certificate does not match"),
])
def test_a_client_without_the_labs_certificates_cannot_connect_to_a_tls_scheduler(how, refusal, says, tls_cluster):
    from distributed import Security

    address = tls_cluster[0].scheduler_address
    where, security = {"no certificate": (address, None),
                       "plain tcp": (address.replace("tls://", "tcp://"), None),
                       "another CA's certificate": (address, Security.temporary())}[how]
    with pytest.raises(refusal, match=says):
        asyncio.run(connect(where, security))


def test_a_client_with_the_labs_certificates_connects_to_the_tls_scheduler(tls_cluster):
    from distributed import Security

    cluster, files = tls_cluster
    asyncio.run(connect(cluster.scheduler_address, Security(
        require_encryption=True, tls_ca_file=files["tls_ca_file"], tls_client_cert=files["tls_cert"],
        tls_client_key=files["tls_key"])))


def first_reply(cluster, files=None):
    """What a bare TLS client (trusting any server) first receives from the scheduler: bytes, b"" (closed) or the
    SSLError of the server's alert; with files, it presents that certificate."""
    host, port = cluster.scheduler_address.removeprefix("tls://").rsplit(":", 1)
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    ctx.check_hostname, ctx.verify_mode = False, ssl.CERT_NONE
    if files:
        ctx.load_cert_chain(files["tls_cert"], files["tls_key"])
    with socket.create_connection((host, int(port)), timeout=10) as raw:
        try:
            with ctx.wrap_socket(raw) as conn:
                return conn.recv(16)                  # a Dask server speaks first (its handshake)
        except ssl.SSLError as e:                     # the server's "certificate required" alert, or its hang-up
            return e


def test_the_tls_scheduler_rejects_a_connection_without_a_client_certificate(tls_cluster):
    reply = first_reply(tls_cluster[0])
    assert reply == b"" or isinstance(reply, ssl.SSLError), reply


def test_the_tls_scheduler_answers_a_connection_with_the_labs_certificate(tls_cluster):
    reply = first_reply(*tls_cluster)
    assert isinstance(reply, bytes) and reply != b"", reply


def test_over_tls_with_the_labs_certificates_reestimate_gives_the_in_process_results(tls_cluster, tmp_path):
    cluster, files = tls_cluster
    rig = RigConfig(n_rows=16, n_cols=16)
    a, b = tmp_path / "a", tmp_path / "b"
    for path in (a, b):
        simulate_session(path, "duck", [5, 17, 29, 41], rig, SimOptions(spp=2, bounces=1, seed=3))
    estimate_session(Session.open(a), ["local"], estimation_config_from_dict(CONFIG), savings=False)
    results = run_dask(session_paths([b]), ["local"], CONFIG, cluster.scheduler_address,
                       cluster=ClusterConfig(**files))
    assert results[0]["ok"], results
    ra, rb = Session.open(a).read_results("local"), Session.open(b).read_results("local")
    for k in ("rho_d", "rho_s", "sigma"):
        np.testing.assert_array_equal(ra.params[k], rb.params[k])

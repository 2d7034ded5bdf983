"""cofact-serve over TLS (websocket/HTTP and gRPC), with a CA and certificates generated here."""

import argparse
import datetime
import ipaddress
import ssl
import urllib.request

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

from cofact_client import ServerUnavailableError
from cofact_client.cli_args import connect_or_report
from cofact_client.grpc_policy import GrpcPolicy
from cofact_client.tls import ClientTLS, add_tls_arguments
from cofact_client.websocket_policy import WebsocketPolicy

pytestmark = pytest.mark.slow
HANDSHAKE_S = 2.0


def _name(common_name):
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _write(path, key, cert):
    path.with_suffix(".key").write_bytes(key.private_bytes(serialization.Encoding.PEM,
                                                           serialization.PrivateFormat.PKCS8,
                                                           serialization.NoEncryption()))
    path.with_suffix(".pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    return str(path.with_suffix(".pem")), str(path.with_suffix(".key"))


def _issue(ca_key, ca_cert, common_name, server: bool, valid_days=(0, 1)):
    """`valid_days`: from and to, in days from now (from a minute earlier)."""
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.UTC)
    start, end = (now + datetime.timedelta(days=d) for d in valid_days)
    builder = (x509.CertificateBuilder().subject_name(_name(common_name)).issuer_name(ca_cert.subject)
               .public_key(key.public_key()).serial_number(x509.random_serial_number())
               .not_valid_before(start - datetime.timedelta(minutes=1)).not_valid_after(end))
    if server:
        builder = builder.add_extension(x509.SubjectAlternativeName(
            [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]), critical=False)
    return key, builder.sign(ca_key, hashes.SHA256())


def _ca(common_name):
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.UTC)
    cert = (x509.CertificateBuilder().subject_name(_name(common_name)).issuer_name(_name(common_name))
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=1)).not_valid_after(now + datetime.timedelta(days=1))
            .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
            .sign(key, hashes.SHA256()))
    return key, cert


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    d = tmp_path_factory.mktemp("pki")
    ca_key, ca_cert = _ca("cofact test CA")
    files = {"ca": _write(d / "ca", ca_key, ca_cert)[0]}
    files["cert"], files["key"] = _write(d / "server", *_issue(ca_key, ca_cert, "cofact-serve", server=True))
    files["client_cert"], files["client_key"] = _write(d / "client", *_issue(ca_key, ca_cert, "robot-1", server=False))
    files["expired_cert"], files["expired_key"] = _write(
        d / "expired", *_issue(ca_key, ca_cert, "cofact-serve", server=True, valid_days=(-30, -1)))
    files["future_cert"], files["future_key"] = _write(
        d / "future", *_issue(ca_key, ca_cert, "cofact-serve", server=True, valid_days=(1, 30)))
    other_key, other_cert = _ca("someone else's CA")
    files["other_client_cert"], files["other_client_key"] = _write(
        d / "stranger", *_issue(other_key, other_cert, "stranger", server=False))
    return files


@pytest.fixture(scope="module")
def tls_server(tmp_path_factory, launch_server, pki):
    s = launch_server(tmp_path_factory.mktemp("tls"), "--tls-cert", pki["cert"], "--tls-key", pki["key"],
                      "--handshake-timeout-s", str(HANDSHAKE_S), tls=pki["ca"])
    yield s
    s.stop()


def test_both_transports_serve_over_tls_and_refuse_plaintext(tls_server, pki, make_libero_observation):
    trusted = ClientTLS(ca=pki["ca"])
    with WebsocketPolicy("127.0.0.1", tls_server.port, tls=trusted) as client:
        assert client.infer(make_libero_observation())["actions"].shape == (10, 7)
    with GrpcPolicy("127.0.0.1", tls_server.grpc_port, tls=trusted) as client:
        assert client.infer(make_libero_observation())["actions"].shape == (10, 7)
    context = ssl.create_default_context(cafile=pki["ca"])
    with urllib.request.urlopen(f"https://127.0.0.1:{tls_server.port}/healthz", context=context, timeout=5) as r:
        assert r.status == 200
    with pytest.raises(ServerUnavailableError, match="no policy server at ws://"):
        WebsocketPolicy("127.0.0.1", tls_server.port, connect_timeout_s=1.0)
    import time

    t0 = time.monotonic()  # gRPC says what failed at once, as the websocket client does
    with pytest.raises(ServerUnavailableError, match="it speaks TLS"):
        GrpcPolicy("127.0.0.1", tls_server.grpc_port, connect_timeout_s=30)
    with pytest.raises(ServerUnavailableError, match="certificate is not trusted"):
        GrpcPolicy("127.0.0.1", tls_server.grpc_port, tls=True, connect_timeout_s=30)
    with pytest.raises(ServerUnavailableError, match="TLS handshake failed"):  # TLS to a plaintext port
        GrpcPolicy("127.0.0.1", _plaintext_port(), tls=trusted, connect_timeout_s=30)
    assert time.monotonic() - t0 < 15
    with pytest.raises(ServerUnavailableError, match="certificate is not trusted"):  # the system CAs do not know ours
        WebsocketPolicy("127.0.0.1", tls_server.port, tls=True, connect_timeout_s=5)


def test_a_stalled_tls_handshake_is_dropped_after_the_handshake_timeout(tls_server):
    import socket
    import time

    for port in (tls_server.port, tls_server.grpc_port):
        t0 = time.monotonic()
        with socket.create_connection(("127.0.0.1", port), timeout=30) as stalled:
            stalled.sendall(b"\x16\x03\x01")  # the first bytes of a ClientHello, then nothing
            try:
                while stalled.recv(4096):
                    pass
            except OSError:
                pass
        assert time.monotonic() - t0 < HANDSHAKE_S + 3.0, (port, time.monotonic() - t0)


def _plaintext_port():
    """A port where a plaintext server answers (a bare HTTP/2-less TCP echo would do; an HTTP server is simplest)."""
    import http.server
    import threading

    httpd = http.server.HTTPServer(("127.0.0.1", 0), http.server.BaseHTTPRequestHandler)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    return httpd.server_address[1]


def test_client_command_lines_take_tls_flags(tls_server, pki, capsys):
    p = argparse.ArgumentParser()
    for flag, default in (("--host", "127.0.0.1"), ("--port", None), ("--transport", "ws"), ("--api-key", None),
                          ("--wait-s", 2.0)):
        p.add_argument(flag, default=default, type=int if flag == "--port" else None)
    add_tls_arguments(p)
    for transport, port in (("ws", tls_server.port), ("grpc", tls_server.grpc_port)):
        policy = connect_or_report(p.parse_args(["--port", str(port), "--transport", transport, "--ca", pki["ca"]]),
                                   "test")
        assert policy is not None and policy.metadata["action_dim"] == 7
        policy.close()
    assert connect_or_report(p.parse_args(["--port", str(tls_server.port), "--ca", "/nonexistent.pem"]), "test") is None
    assert capsys.readouterr().err.strip() == "test: TLS CA /nonexistent.pem: no such file"


def test_mutual_tls_wants_a_client_certificate_from_the_ca(tmp_path, launch_server, pki, make_libero_observation):
    server = launch_server(tmp_path, "--tls-cert", pki["cert"], "--tls-key", pki["key"], "--tls-client-ca", pki["ca"],
                           tls=pki["ca"], tls_client=(pki["client_cert"], pki["client_key"]))
    try:
        robot = ClientTLS(pki["ca"], pki["client_cert"], pki["client_key"])
        for policy in (WebsocketPolicy, GrpcPolicy):
            port = server.port if policy is WebsocketPolicy else server.grpc_port
            with policy("127.0.0.1", port, tls=robot) as client:
                assert client.infer(make_libero_observation())["actions"].shape == (10, 7)
            for refused in (ClientTLS(pki["ca"]),
                            ClientTLS(pki["ca"], pki["other_client_cert"], pki["other_client_key"])):
                with pytest.raises(ServerUnavailableError,
                                   match=None if policy is WebsocketPolicy else "refused this client's certificate"):
                    policy("127.0.0.1", port, tls=refused, connect_timeout_s=1.5 if policy is WebsocketPolicy else 30)
    finally:
        server.stop()


def test_unusable_tls_files_are_one_line_and_exit_2(pki, tmp_path):
    import subprocess
    import sys

    for flags, message in ((["--tls-cert", pki["cert"]], "--tls-cert and --tls-key go together"),
                           (["--tls-cert", pki["cert"], "--tls-key", pki["ca"]], "cannot load the certificate and key"),
                           (["--tls-cert", str(tmp_path / "missing.pem"), "--tls-key", pki["key"]], "no such file")):
        done = subprocess.run([sys.executable, "-m", "cofact_server.serving.cli", "--port", "0", "--grpc-port", "-1", *flags],
                              capture_output=True, text=True, timeout=60)
        assert done.returncode == 2 and message in done.stderr, done.stderr
        assert len(done.stderr.strip().splitlines()) == 1


def test_an_expired_or_not_yet_valid_certificate_is_warned_about_at_start(tls_server, tmp_path, launch_server, pki):
    """Such a certificate still loads (so the server starts), but every client will refuse it: the log says so,
    before the model loads; a valid one is not warned about."""
    import time

    assert "clients will refuse it" not in tls_server.log()
    for which in ("expired", "future"):
        server = launch_server(tmp_path, "--tls-cert", pki[f"{which}_cert"], "--tls-key", pki[f"{which}_key"],
                               wait=False, tls=pki["ca"])
        try:
            deadline = time.monotonic() + 120
            while not any(line in server.log() for line in ("clients will refuse it", "cofact-serve ready")):
                assert server.proc.poll() is None and time.monotonic() < deadline, server.log()
                time.sleep(0.2)
            warning = next((line for line in server.log().splitlines() if "clients will refuse it" in line), None)
            assert warning is not None, f"no warning for the {which} certificate:\n{server.log()}"
            assert "WARNING" in warning and pki[f"{which}_cert"] in warning and "valid only from" in warning
        finally:
            server.stop()

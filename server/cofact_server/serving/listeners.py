"""What cofact-serve checks before it loads anything: its ports are free and its TLS files load.

Each problem is a StartupError whose message is one line for the operator (the CLI exits 2).
"""

from __future__ import annotations

import datetime
import logging
import socket
import ssl
from dataclasses import dataclass
from pathlib import Path

from cofact_server.serving.errors import StartupError

log = logging.getLogger("cofact_server")


def bind_tcp(host: str, port: int, what: str) -> socket.socket:
    """A listening socket on host:port, refusing a port another process listens on.

    SO_REUSEADDR only lets us rebind over TIME_WAIT leftovers; without SO_REUSEPORT a second server
    cannot share the port.
    """
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        raise StartupError(f"cannot resolve --host {host!r}: {exc.strerror}") from None
    family, kind, proto, _, address = infos[0]
    sock = socket.socket(family, kind, proto)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind(address)
        sock.listen(2048)
    except OSError as exc:
        sock.close()
        raise StartupError(f"cannot listen for {what} on {host}:{port}: {exc.strerror or exc}") from None
    sock.set_inheritable(True)
    return sock


@dataclass(frozen=True)
class TLSFiles:
    """The server's certificate and key (PEM); with client_ca, clients must present a certificate it signed."""

    cert: str
    key: str
    client_ca: str | None = None

    def check(self) -> None:
        for flag, path in (("--tls-cert", self.cert), ("--tls-key", self.key), ("--tls-client-ca", self.client_ca)):
            if path is not None and not Path(path).is_file():
                raise StartupError(f"{flag} {path}: no such file")
        context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
        try:
            context.load_cert_chain(self.cert, self.key)
        except (ssl.SSLError, OSError) as exc:
            raise StartupError(f"--tls-cert/--tls-key: cannot load the certificate and key ({exc})") from None
        self._warn_if_expired()
        if self.client_ca:
            try:
                context.load_verify_locations(self.client_ca)
            except (ssl.SSLError, OSError) as exc:
                raise StartupError(f"--tls-client-ca {self.client_ca}: not a PEM CA certificate ({exc})") from None

    def _warn_if_expired(self) -> None:
        """An expired (or not yet valid) certificate still loads, but every client will refuse it: say so."""
        try:
            from cryptography import x509
        except ImportError:
            return
        try:
            cert = x509.load_pem_x509_certificate(Path(self.cert).read_bytes())
        except ValueError:
            return
        now = datetime.datetime.now(datetime.UTC)
        if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
            log.warning("--tls-cert %s is valid only from %s to %s: clients will refuse it", self.cert,
                        cert.not_valid_before_utc.isoformat(), cert.not_valid_after_utc.isoformat())

    def uvicorn_options(self) -> dict:
        return {"ssl_certfile": self.cert, "ssl_keyfile": self.key, "ssl_ca_certs": self.client_ca,
                "ssl_cert_reqs": ssl.CERT_REQUIRED if self.client_ca else ssl.CERT_NONE}

    def grpc_credentials(self):
        import grpc

        ca = Path(self.client_ca).read_bytes() if self.client_ca else None
        return grpc.ssl_server_credentials([(Path(self.key).read_bytes(), Path(self.cert).read_bytes())],
                                           root_certificates=ca, require_client_auth=ca is not None)

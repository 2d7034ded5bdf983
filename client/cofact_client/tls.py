"""TLS on the client side: the server's CA (or the system's), and a client certificate for mutual TLS."""

from __future__ import annotations

import argparse
import ssl
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class ClientTLS:
    ca: str | None = None  # PEM CA that signed the server's certificate; None: the system's CAs
    cert: str | None = None  # PEM client certificate (servers started with --tls-client-ca ask for one)
    key: str | None = None

    def __post_init__(self) -> None:
        if bool(self.cert) != bool(self.key):
            raise ValueError("a client certificate needs both cert and key")
        for what, path in (("CA", self.ca), ("client certificate", self.cert), ("client key", self.key)):
            if path is not None and not Path(path).is_file():
                raise ValueError(f"TLS {what} {path}: no such file")

    def ssl_context(self) -> ssl.SSLContext:
        context = ssl.create_default_context(cafile=self.ca)
        if self.cert:
            context.load_cert_chain(self.cert, self.key)
        return context

    def grpc_credentials(self):
        import grpc

        def read(path: str | None) -> bytes | None:
            return Path(path).read_bytes() if path else None

        return grpc.ssl_channel_credentials(root_certificates=read(self.ca), private_key=read(self.key),
                                            certificate_chain=read(self.cert))


def add_tls_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--tls", action="store_true", help="connect over TLS (wss://, secure gRPC); implied by --ca")
    p.add_argument("--ca", default=None, help="PEM CA of the server's certificate (default: the system's CAs)")
    p.add_argument("--tls-client-cert", default=None, help="PEM client certificate, for servers that require one")
    p.add_argument("--tls-client-key", default=None, help="PEM key of --tls-client-cert")


def tls_from_args(args: argparse.Namespace) -> ClientTLS | None:
    """The TLS settings the command line asked for (None: plaintext); ValueError names a bad flag."""
    ca, cert, key = args.ca, args.tls_client_cert, args.tls_client_key
    if not (args.tls or ca or cert):
        return None
    return ClientTLS(ca, cert, key)

"""Where a client's policy server is and how to reach it, parsed once from the command line into a frozen dataclass
(the simulators' evaluations and the robot clients share it)."""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass

from cofact_client.tls import ClientTLS


@dataclass(frozen=True)
class Connection:
    host: str = "127.0.0.1"
    port: int | None = None  # None: the transport's default port
    transport: str = "ws"
    api_key: str | None = None
    wait_s: float = 60.0
    tls: ClientTLS | None = None

    def connect(self, **kwargs):
        """A connected policy (raises PolicyError when the server cannot be reached within wait_s)."""
        from cofact_client import connect

        return connect(self.host, self.port, self.transport, api_key=self.api_key, connect_timeout_s=self.wait_s,
                       tls=self.tls, **kwargs)

    def connect_or_report(self, prog: str):
        """A connected policy, or None after printing why the server could not be reached."""
        from cofact_client import PolicyError

        try:
            return self.connect()
        except PolicyError as exc:
            print(f"{prog}: cannot reach the policy server: {exc}", file=sys.stderr)
        return None


def connection_from_args(args: argparse.Namespace) -> Connection:
    """The connection the parsed command line describes (ValueError names a bad TLS flag)."""
    from cofact_client.tls import tls_from_args

    return Connection(args.host, args.port, args.transport, args.api_key, args.wait_s, tls_from_args(args))

"""Starting cofact-serve as a child process on free loopback ports (demos, benchmarks, tests)."""

from __future__ import annotations

import signal
import socket
import ssl
import subprocess
import sys
import time
import urllib.request
from dataclasses import dataclass


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class LocalServer:
    proc: subprocess.Popen
    port: int
    grpc_port: int
    ca: str | None = None  # set for a server started with --tls-cert: its CA, so probes use https
    client_cert: tuple[str, str] | None = None  # (cert, key) for a server that wants client certificates

    def ssl_context(self) -> ssl.SSLContext | None:
        if self.ca is None:
            return None
        context = ssl.create_default_context(cafile=self.ca)
        if self.client_cert:
            context.load_cert_chain(*self.client_cert)
        return context

    def ready(self) -> bool:
        scheme = "https" if self.ca else "http"
        try:
            with urllib.request.urlopen(f"{scheme}://127.0.0.1:{self.port}/readyz", timeout=2,
                                        context=self.ssl_context()) as r:
                return r.status == 200
        except OSError:
            return False

    def wait_ready(self, timeout_s: float = 300.0) -> LocalServer:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"cofact-serve exited with code {self.proc.returncode}")
            if self.ready():
                return self
            time.sleep(0.2)
        self.stop(signal.SIGKILL)
        raise RuntimeError(f"cofact-serve was not ready within {timeout_s:g} s")

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 60.0) -> int:
        """SIGTERM drains in-flight work first; SIGKILL after timeout_s."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                return self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                return self.proc.wait()
        return self.proc.returncode


def start_server(*args: str, port: int | None = None, grpc: bool = True, grpc_port: int | None = None,
                 **popen) -> LocalServer:
    """`python -m cofact_server.serving.cli --port P --grpc-port G *args` (not yet waited for)."""
    port = port or free_port()
    grpc_port = grpc_port or (free_port() if grpc else -1)
    cmd = [sys.executable, "-m", "cofact_server.serving.cli", "--port", str(port), "--grpc-port", str(grpc_port), *args]
    return LocalServer(subprocess.Popen(cmd, **popen), port, grpc_port)

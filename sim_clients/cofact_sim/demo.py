"""`make demo`: start cofact-serve on the bundled tiny checkpoint, run one short LIBERO-goal episode
against it through `cofact-client libero`, print the summary, stop the server."""

from __future__ import annotations

import argparse
import signal
import socket
import subprocess
import sys
import time
import urllib.request


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_ready(port: int, proc: subprocess.Popen, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"cofact-serve exited with code {proc.returncode}")
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/readyz", timeout=2) as r:
                if r.status == 200:
                    return
        except OSError:
            time.sleep(0.3)
    raise SystemExit("cofact-serve did not become ready")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--max-steps", type=int, default=40)
    p.add_argument("--out", default="out/demo")
    args = p.parse_args(argv)
    port = _free_port()
    server = subprocess.Popen([sys.executable, "-m", "cofact_server.cli", "--port", str(port), "--grpc-port", "-1",
                               "--threads", "1", "--device", "cpu"])
    try:
        _wait_ready(port, server, 120)
        print(f"cofact-serve is up on port {port}; running one LIBERO-goal episode", flush=True)
        client = subprocess.run([sys.executable, "-m", "cofact_client.cli", "libero", "--suite", "goal", "--tasks",
                                 "0", "--episodes", "1", "--max-steps", str(args.max_steps), "--port", str(port),
                                 "--out", args.out, "--video-dir", f"{args.out}/videos"])
    finally:
        server.send_signal(signal.SIGTERM)
        server.wait(60)
    sys.exit(client.returncode)


if __name__ == "__main__":
    main()

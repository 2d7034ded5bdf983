"""`make demo`: start cofact-serve on the bundled tiny checkpoint, run one short LIBERO-goal episode
against it through `cofact-client libero`, print the summary, stop the server."""

from __future__ import annotations

import argparse
import subprocess
import sys

from cofact_server.launch import start_server


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--max-steps", type=int, default=40)
    p.add_argument("--out", default="out/demo")
    args = p.parse_args(argv)
    server = start_server("--threads", "1", "--device", "cpu", grpc=False)
    try:
        server.wait_ready(120)
        print(f"cofact-serve is up on port {server.port}; running one LIBERO-goal episode", flush=True)
        client = subprocess.run([sys.executable, "-m", "cofact_client.cli", "libero", "--suite", "goal", "--tasks",
                                 "0", "--episodes", "1", "--max-steps", str(args.max_steps), "--port",
                                 str(server.port), "--out", args.out, "--video-dir", f"{args.out}/videos"])
    finally:
        server.stop()
    sys.exit(client.returncode)


if __name__ == "__main__":
    main()

"""Latency of the CofactPI05 modes on one device:
the command line of `cofact_lab.model_bench` (its --help says the rest)."""

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from cofact_lab.model_bench import main  # noqa: E402

if __name__ == "__main__":
    main()

"""The GPU check's steps (bench/gpu_check.sh runs each under its own time budget):
the command line of `cofact_lab.gpu_check` (its --help says the rest)."""

import os
import sys

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from cofact_lab.gpu_check import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())

"""The bfloat16-vs-float32 action gap on one checkpoint:
the command line of `cofact_lab.bf16_gap` (its --help says the rest)."""

import os
import sys

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from cofact_lab.bf16_gap import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(0 if main() else 1)

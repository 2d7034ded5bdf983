"""Guidance at every scale on the reaching benchmark:
the command line of `cofact_lab.reach_sweep` (its --help says the rest)."""

import os
import sys

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from cofact_lab.reach_sweep import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())

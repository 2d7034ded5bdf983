"""The vision-override benchmark at small scale:
the command line of `cofact_lab.reach_benchmark` (its --help says the rest)."""

import os
import sys

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from cofact_lab.reach_benchmark import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())

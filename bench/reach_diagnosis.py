"""Why output-level guidance recovers so little, measured in process on conflict episodes:
the command line of `cofact_lab.reach_diagnosis` (its --help says the rest)."""

import os
import sys

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from cofact_lab.reach_diagnosis import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())

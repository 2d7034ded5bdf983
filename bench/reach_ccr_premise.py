"""Does CCR's premise hold at this scale? What the bias basis spans in the K/V features:
the command line of `cofact_lab.reach_ccr_premise` (its --help says the rest)."""

import os
import sys

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from cofact_lab.reach_ccr_premise import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())

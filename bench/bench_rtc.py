"""Real-time chunking under inference delay, in the reaching world and on the fake PiPer:
the command line of `cofact_lab.rtc_bench` (its --help says the rest)."""

import os
import sys

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from cofact_lab.rtc_bench import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())

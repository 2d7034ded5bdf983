"""Regenerate the reach benchmark's tables and plots (docs/benchmark.md) from docs/reach/:
the command line of `cofact_lab.reach_report` (its --help says the rest)."""

import sys

from cofact_lab.reach_report import main

if __name__ == "__main__":
    sys.exit(main())

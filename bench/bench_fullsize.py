"""A full-size pi0.5 (3.35 B parameters, seeded random weights) served by cofact-serve on this CPU:
the command line of `cofact_lab.fullsize_bench` (its --help says the rest)."""

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from cofact_lab.fullsize_bench import main  # noqa: E402

if __name__ == "__main__":
    main()

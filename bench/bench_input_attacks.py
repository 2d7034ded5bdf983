"""What hostile inputs cost everyone else, on a real cofact-serve on loopback:
the command line of `cofact_lab.input_attacks` (its --help says the rest)."""

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from cofact_lab.input_attacks import main  # noqa: E402

if __name__ == "__main__":
    main()

"""A keyed client's latency while peers without the key attack cofact-serve's ports:
the command line of `cofact_lab.transport_attacks` (its --help says the rest)."""

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from cofact_lab.transport_attacks import main  # noqa: E402

if __name__ == "__main__":
    main()

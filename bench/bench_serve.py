"""Load generator for cofact-serve on loopback: batching against serial:
the command line of `cofact_lab.serve_load` (its --help says the rest)."""

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from cofact_lab.serve_load import main  # noqa: E402

if __name__ == "__main__":
    main()

"""lerobot-eval's success on the reach world against cofact-client reach's, on the same episodes:
the command line of `cofact_lab.lerobot_eval_reach` (its --help says the rest)."""

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from cofact_lab.lerobot_eval_reach import main  # noqa: E402

if __name__ == "__main__":
    main()

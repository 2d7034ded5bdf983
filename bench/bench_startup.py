"""cofact-serve's start-up on a checkpoint, seconds to /readyz:
the command line of `cofact_lab.startup_bench` (its --help says the rest)."""

from cofact_lab.startup_bench import main

if __name__ == "__main__":
    main()

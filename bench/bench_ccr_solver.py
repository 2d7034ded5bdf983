"""The CCR eigen-solve per --ccr-solver at pi0.5's shapes:
the command line of `cofact_lab.ccr_solver_timing` (its --help says the rest)."""

from cofact_lab.ccr_solver_timing import main

if __name__ == "__main__":
    main()

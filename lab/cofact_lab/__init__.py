"""Work that runs the model in process beside the simulators: the reaching world's demonstrations,
training and word-swap probe, the quick-start demo (a server and its clients together), and the benchmarks whose
command lines are bench/*.py. The simulator clients (cofact_sim) only talk to a server; this room may import both."""

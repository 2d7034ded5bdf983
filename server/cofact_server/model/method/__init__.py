"""The method's math: guidance (OPG, CFG, ...), CCR, the task span of a prompt. Pure tensors, no I/O."""

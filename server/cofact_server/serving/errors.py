"""The error cofact-serve raises when it cannot start as configured: a busy port, unreadable TLS files, a checkpoint
that does not load, CCR layers the model lacks. Its message is one line for the operator; the CLI exits 2."""


class StartupError(RuntimeError):
    """The server cannot start as configured; the message says what is wrong, in one line."""

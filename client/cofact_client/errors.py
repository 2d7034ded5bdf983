"""Errors a policy call can raise, the same for every transport."""


class PolicyError(RuntimeError):
    """The server answered with an error (its message names what was wrong)."""


class InvalidRequestError(PolicyError):
    """The request was malformed: a missing key, a wrong dtype or shape, a bad parameter."""


class OverloadedError(PolicyError):
    """The server's queue is full; try again later."""


class UnauthenticatedError(PolicyError):
    """The server requires an api key and this one is missing or wrong."""


class DeadlineExceededError(PolicyError):  # the wire code DEADLINE_EXCEEDED (the builtin TimeoutError is an OSError)
    """No answer within the deadline; the session was closed so a late reply cannot be mistaken for the next."""


class ServerUnavailableError(PolicyError):
    """The server cannot be reached or is shutting down."""


# Error codes on the wire (websocket error frames start with "<code>: ").
CODES = {
    "INVALID_ARGUMENT": InvalidRequestError,
    "RESOURCE_EXHAUSTED": OverloadedError,
    "UNAUTHENTICATED": UnauthenticatedError,
    "DEADLINE_EXCEEDED": DeadlineExceededError,
    "UNAVAILABLE": ServerUnavailableError,
    "INTERNAL": PolicyError,
}


def error_from_text(text: str) -> PolicyError:
    code, _, message = text.partition(": ")
    return CODES.get(code, PolicyError)(text if code not in CODES else message)

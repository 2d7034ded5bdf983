"""CofactVLA thin client: one Policy interface over websocket (openpi protocol) or gRPC. Imports no torch."""

from cofact_client.errors import (
    DeadlineExceededError,
    InvalidRequestError,
    OverloadedError,
    PolicyError,
    ServerUnavailableError,
    UnauthenticatedError,
)
from cofact_client.policy import Policy

__all__ = ["Policy", "PolicyError", "InvalidRequestError", "OverloadedError", "ServerUnavailableError",
           "DeadlineExceededError", "UnauthenticatedError", "connect"]


def connect(host: str = "127.0.0.1", port: int | None = None, transport: str = "ws", **kwargs) -> Policy:
    """A connected Policy over the chosen transport ("ws" or "grpc")."""
    if transport == "ws":
        from cofact_client.websocket_policy import WebsocketPolicy

        return WebsocketPolicy(host, 8000 if port is None else port, **kwargs)
    if transport == "grpc":
        from cofact_client.grpc_policy import GrpcPolicy

        return GrpcPolicy(host, 50051 if port is None else port, **kwargs)
    raise ValueError(f"unknown transport {transport!r}; expected 'ws' or 'grpc'")

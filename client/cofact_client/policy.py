"""The one interface every transport implements."""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable


@runtime_checkable
class Policy(Protocol):
    def infer(self, obs: dict[str, Any], **cofact: Any) -> dict[str, Any]:
        """Send one observation; returns {"actions": [H, D] array, "server_timing": {...}, ...}.

        Keyword arguments mode/gamma/beta/seed override the server's CofactVLA defaults for this call.
        """

    @property
    def metadata(self) -> dict[str, Any]:
        """What the server said about its policy when the session opened."""

    def get_server_metadata(self) -> dict[str, Any]:
        """The same document (openpi's name for it); cofact_client.metadata.ServerMetadata.from_wire() types it."""

    def close(self) -> None: ...

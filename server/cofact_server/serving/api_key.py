"""Where a request carries the api key: one rule for the websocket, HTTP and gRPC alike.

`Authorization: Api-Key <key>` (openpi's header; the bare key is accepted too) when that header is sent, even
empty; else `X-Api-Key: <key>`. Either header sent more than once is refused: proxies and frameworks disagree
on which of several copies counts, so taking one would let a proxy check a different key than the server.
"""

from __future__ import annotations

import hmac
from collections.abc import Iterable

AUTHORIZATION, FALLBACK, SCHEME = "authorization", "x-api-key", "Api-Key "


class KeyHeaderError(ValueError):
    """The request's key headers break the rule (one line, for the caller)."""


def presented_key(headers: Iterable[tuple[str | bytes, str | bytes]]) -> str | None:
    """The key a request presents (None: neither header was sent); raises KeyHeaderError for repeated headers.

    `headers`: name/value pairs as the transport received them (ASGI's bytes, gRPC metadata's str)."""
    found: dict[str, list[str]] = {AUTHORIZATION: [], FALLBACK: []}
    for name, value in headers:
        name = (name.decode("latin-1") if isinstance(name, bytes) else name).lower()
        if name in found:
            found[name].append(value.decode("latin-1") if isinstance(value, bytes) else value)
    for name, values in found.items():
        if len(values) > 1:
            raise KeyHeaderError(f"more than one {name} header: send the api key once")
    if found[AUTHORIZATION]:
        return found[AUTHORIZATION][0].strip().removeprefix(SCHEME).strip()
    if found[FALLBACK]:
        return found[FALLBACK][0].strip()
    return None


def key_matches(presented: str | None, expected: str) -> bool:
    """Compared in constant time, so the reply's timing says nothing about how much of the key was right."""
    return bool(presented) and hmac.compare_digest(presented.encode(), expected.encode())

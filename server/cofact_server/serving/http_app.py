"""FastAPI app on one port: the openpi-compatible websocket at "/" plus HTTP health, readiness,
Prometheus metrics and metadata (all readable with curl)."""

from __future__ import annotations

import asyncio
import logging
import uuid

from fastapi import FastAPI, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import JSONResponse, PlainTextResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST

from cofact_client.codec import DecodeError, packb, unpackb
from cofact_server.serving.schema import RequestError
from cofact_server.serving.service import CofactService

log = logging.getLogger(__name__)
LARGE_FRAME_BYTES = 1 << 20  # frames above this are decoded on a thread, off the event loop


def create_app(service: CofactService) -> FastAPI:
    app = FastAPI(title="cofact-serve", docs_url=None, redoc_url=None, openapi_url=None)  # no open schema route

    # HEAD too: load balancers probe with it (Starlette sends a HEAD reply's headers without its body)
    @app.api_route("/healthz", methods=["GET", "HEAD"])
    async def healthz():
        return {"status": "ok"}

    @app.api_route("/readyz", methods=["GET", "HEAD"])
    async def readyz():
        body = await service.readiness()
        if body is None:
            return JSONResponse({"status": "not ready"}, status_code=503)
        return body if body["status"] == "ready" else JSONResponse(body, status_code=503)

    def check_access(request: Request) -> None:
        service.check_access(request.headers.raw, "http")

    @app.get("/metrics")
    async def metrics(request: Request):
        if not service.metrics_public:
            try:
                check_access(request)
            except RequestError as exc:
                return PlainTextResponse(f"{exc}\n", status_code=401)
        return Response(await service.metrics_text(), media_type=CONTENT_TYPE_LATEST)

    @app.get("/v1/metadata")
    async def metadata(request: Request):
        try:
            check_access(request)
            return service.metadata_wire()
        except RequestError as exc:
            return JSONResponse({"error": str(exc)}, status_code=401 if exc.code == "UNAUTHENTICATED" else 503)

    @app.websocket("/")
    async def websocket_policy(ws: WebSocket):
        await serve_websocket(service, ws)

    return app


async def serve_websocket(service: CofactService, ws: WebSocket) -> None:
    """openpi's protocol: metadata frame, then one msgpack reply per msgpack request; an error
    is a text frame to this client only, and the session stays open. A session that sends nothing
    (or only part of a frame) for idle_timeout_s is closed with code 1001."""
    try:
        service.check_access(ws.headers.raw, "ws")
    except RequestError as exc:
        await _deny(ws, 401, f"{exc.code}: {exc}")
        return
    if service.draining:
        await _deny(ws, 503, "UNAVAILABLE: the server is shutting down")
        return
    if not service.ready:
        await _deny(ws, 503, "UNAVAILABLE: the model is not ready yet")
        return
    await ws.accept()
    session = uuid.uuid4().hex  # keeps this connection on one replica of a multi-replica backend
    try:
        await ws.send_bytes(packb(service.metadata_wire()))
        idle_s = service.connections.idle_timeout_s
        while True:
            try:
                message = await asyncio.wait_for(ws.receive(), idle_s)
            except TimeoutError:
                await ws.close(code=1001, reason=f"idle for {idle_s:g} s")
                return
            if message["type"] == "websocket.disconnect":
                return
            reply = await _answer(service, message, session)
            if isinstance(reply, str):
                await ws.send_text(reply)
            else:
                await ws.send_bytes(reply)
    except (WebSocketDisconnect, RuntimeError):  # the client left; its pending result is dropped
        return
    finally:
        service.end_session(session)


async def _deny(ws: WebSocket, status: int, text: str) -> None:
    """Refuse the handshake with an HTTP status and a body saying why (plain 403 where unsupported)."""
    try:
        await ws.send_denial_response(PlainTextResponse(text, status_code=status))
    except RuntimeError:
        await ws.close(code=1008 if status == 401 else 1013, reason=text)


async def _answer(service: CofactService, message: dict, session: str) -> bytes | str:
    """The reply frame for one received frame: msgpack bytes, or an error text "<CODE>: <message>"."""
    data = message.get("bytes")
    try:
        with service.counted("ws"):
            if data is None:
                raise RequestError("expected a binary msgpack frame, got a text frame")
            service.check_size(len(data))
            try:
                if len(data) > LARGE_FRAME_BYTES:  # copying megabytes out of a frame would hold the event loop
                    observation = await asyncio.to_thread(unpackb, data, service.max_frame_items)
                else:
                    observation = unpackb(data, service.max_frame_items)
            except DecodeError as exc:
                raise RequestError(str(exc)) from exc
        return packb(await service.infer(observation, "ws", session))
    except RequestError as exc:  # counted by the service
        return f"{exc.code}: {exc}"
    except Exception:  # a bug, not the caller's fault: logged, and the session goes on
        log.exception("websocket request failed")
        service.metrics.request_failure.labels("ws", "INTERNAL").inc()
        return "INTERNAL: internal error (logged by the server)"

"""A WebSocket relay in front of foxglove-sdk's server that also speaks ``foxglove.websocket.v1``.

foxglove-sdk 0.30 negotiates only ``foxglove.sdk.v1``, the successor name of
``foxglove.websocket.v1``; Foxglove's reference client (``@foxglove/ws-protocol``) and
Lichtblick offer only the older name, so the sdk answers them HTTP 400. The two names are the
same protocol (github.com/foxglove/ws-protocol ``docs/spec.md``), so the relay accepts either on
the public port, opens one upstream connection per client to the sdk's server on loopback
with ``foxglove.sdk.v1``, and copies frames both ways unchanged (text stays text, binary stays
binary). It runs on its own thread with its own asyncio loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
from collections.abc import Sequence
from http import HTTPStatus

from websockets.asyncio.client import ClientConnection, connect
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response
from websockets.typing import Subprotocol

__all__ = ["SDK_SUBPROTOCOL", "SUBPROTOCOLS", "SubprotocolRelay"]

SDK_SUBPROTOCOL = Subprotocol("foxglove.sdk.v1")
#: what the relay accepts, in this order of preference
SUBPROTOCOLS = (SDK_SUBPROTOCOL, Subprotocol("foxglove.websocket.v1"))

log = logging.getLogger("moirs.foxglove.relay")


def _select(_connection: ServerConnection, offered: Sequence[Subprotocol]) -> Subprotocol | None:
    for name in SUBPROTOCOLS:
        if name in offered:
            return name
    return None  # not reached: _refuse_others answered HTTP 400 first


def _refuse_others(connection: ServerConnection, request: Request) -> Response | None:
    """HTTP 400 for a client that offers neither name, as the sdk's server answers."""
    offered = {
        name.strip()
        for header in request.headers.get_all("Sec-WebSocket-Protocol")
        for name in header.split(",")
    }
    if offered.isdisjoint(SUBPROTOCOLS):
        wanted = " or ".join(SUBPROTOCOLS)
        return connection.respond(
            HTTPStatus.BAD_REQUEST, f"offer the subprotocol {wanted}, got {sorted(offered)}\n"
        )
    return None


#: a close handshake the other side does not finish is given up after this
CLOSE_TIMEOUT_S = 1.0


async def _pump(
    source: ServerConnection | ClientConnection, sink: ServerConnection | ClientConnection
) -> None:
    with contextlib.suppress(ConnectionClosed):
        async for frame in source:
            await sink.send(frame)


class SubprotocolRelay:
    """Listens on ``host:port`` (0: a free one, :attr:`port`), relays to ``upstream_port``."""

    def __init__(self, host: str, port: int, upstream_port: int) -> None:
        self._upstream = f"ws://127.0.0.1:{upstream_port}"
        self._loop = asyncio.new_event_loop()
        self._server: Server | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(
            target=self._run, args=(host, port), daemon=True, name="fg-relay"
        )
        self._thread.start()
        self._ready.wait()
        if self._error is not None:
            raise self._error
        assert self._server is not None
        self.port: int = self._server.sockets[0].getsockname()[1]

    def _run(self, host: str, port: int) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._server = self._loop.run_until_complete(self._start(host, port))
        except BaseException as exc:  # reported to the constructor, e.g. the port is taken
            self._error = exc
            self._ready.set()
            return
        self._ready.set()
        self._loop.run_forever()

    async def _start(self, host: str, port: int) -> Server:
        return await serve(
            self._relay,
            host,
            port,
            subprotocols=list(SUBPROTOCOLS),
            select_subprotocol=_select,
            process_request=_refuse_others,
            compression=None,  # the sdk sends no compressed frames either
            max_size=None,
            close_timeout=CLOSE_TIMEOUT_S,
        )

    async def _relay(self, client: ServerConnection) -> None:
        try:
            upstream = await connect(
                self._upstream,
                subprotocols=[SDK_SUBPROTOCOL],
                compression=None,
                max_size=None,
                close_timeout=CLOSE_TIMEOUT_S,
            )
        except OSError as exc:
            log.warning("Foxglove relay: the sdk server at %s refused: %s", self._upstream, exc)
            await client.close(1011, "upstream unavailable")
            return
        async with upstream:
            tasks = [
                asyncio.ensure_future(_pump(client, upstream)),
                asyncio.ensure_future(_pump(upstream, client)),
            ]
            _done, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            for task in pending:
                task.cancel()
        await client.close()

    def close(self) -> None:
        async def stop() -> None:
            if self._server is not None:
                self._server.close()
                await self._server.wait_closed()

        if self._loop.is_running():
            asyncio.run_coroutine_threadsafe(stop(), self._loop).result(timeout=10)
            self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout=10)

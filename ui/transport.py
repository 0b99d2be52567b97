"""The GUI's transport: one aiohttp server on its own thread and event loop.

It serves the two pages and their static files, guards every request (a loopback name,
the bind address or an allowed host in ``Host``; no foreign ``Origin``; the operator's
token for the operator's page) and runs the channels' WebSocket routes. Channels hand it
work from any thread through :meth:`WebTransport.call`; sockets belong to the loop.
"""

from __future__ import annotations

import asyncio
import hmac
import ipaddress
import logging
import threading
from collections.abc import Awaitable, Callable, Sequence
from importlib import resources
from typing import Any
from urllib.parse import urlsplit

from aiohttp import web

__all__ = ["WebTransport", "is_loopback", "read_static"]

log = logging.getLogger(__name__)

_STATIC_TYPES = {".js": "application/javascript", ".css": "text/css"}
_PAGE_HEADERS = {"Cache-Control": "no-store", "Referrer-Policy": "no-referrer"}


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _hostname(netloc: str) -> str | None:
    """The host name of a ``Host`` header or URL authority (``[::1]:80`` -> ``::1``)."""
    try:
        return urlsplit(f"//{netloc}").hostname
    except ValueError:
        return None


def read_static(name: str) -> str:
    return resources.files("errloop.ui").joinpath("static", name).read_text(encoding="utf-8")


async def _no_content(request: web.Request) -> web.Response:
    return web.Response(status=204)


class WebTransport:
    """HTTP + WebSocket serving on a thread of its own; ``start()``/``stop()`` (idempotent).

    Channels add their WebSocket routes, a coroutine that closes their sockets on
    shutdown and periodic work before :meth:`start`."""

    def __init__(self, host: str, port: int, token: str, allowed_hosts: Sequence[str] = ()) -> None:
        self.host, self.port = host, port
        #: Needed by the operator's page, its WebSocket and every control.
        self.token = token
        #: Host names besides loopback's under which browsers may reach the server.
        self.allowed_hosts = frozenset(h.strip("[]").lower() for h in allowed_hosts)
        if host not in ("", "0.0.0.0", "::"):
            self.allowed_hosts |= {host.lower()}
        self._static_names = frozenset(
            p.name for p in resources.files("errloop.ui").joinpath("static").iterdir()
            if p.name[p.name.rfind("."):] in _STATIC_TYPES)
        self._routes: list[web.RouteDef] = []
        self._closers: list[Callable[[], Awaitable[None]]] = []
        self._periodic: list[Callable[[], Awaitable[None]]] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._runner: web.AppRunner | None = None
        self._ready = threading.Event()
        self._stop_requested = False
        self._start_error: BaseException | None = None

    def add_channel(self, routes: Sequence[web.RouteDef], close: Callable[[], Awaitable[None]],
                    periodic: Callable[[], Awaitable[None]] | None = None) -> None:
        self._routes += routes
        self._closers.append(close)
        if periodic is not None:
            self._periodic.append(periodic)

    # ----------------------------------------------------------------- lifecycle

    @property
    def url(self) -> str:
        host = self.host if ":" not in self.host else f"[{self.host}]"
        return f"http://{host}:{self.port}"

    @property
    def started(self) -> bool:
        return self._thread is not None

    def start(self, timeout: float) -> None:
        self._thread = threading.Thread(target=self._serve, name="ui-server", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout):
            raise TimeoutError(f"GUI server did not start within {timeout} s")
        if self._start_error is not None:
            self._thread.join(timeout)
            self._thread = None
            raise OSError(f"GUI server cannot listen on {self.host}:{self.port}: "
                          f"{self._start_error}") from self._start_error

    def stop(self, timeout: float) -> None:
        if self._thread is None:
            return
        loop = self._loop
        if loop is not None and not self._stop_requested:
            self._stop_requested = True
            loop.call_soon_threadsafe(loop.stop)
        self._thread.join(timeout)
        if self._thread.is_alive():
            raise TimeoutError(f"GUI server thread did not stop within {timeout} s")
        self._thread = None

    def _serve(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        asyncio.set_event_loop(loop)
        try:
            loop.run_until_complete(self._setup())
        except BaseException as exc:  # noqa: BLE001 - reported to start()
            self._start_error = exc
            self._ready.set()
            loop.close()
            return
        self._ready.set()
        tasks = [loop.create_task(work()) for work in self._periodic]
        try:
            loop.run_forever()
        finally:
            for task in tasks:
                task.cancel()
            loop.run_until_complete(self._teardown())
            # sends still under way (a frame being compressed) end before the loop closes
            left = asyncio.all_tasks(loop)
            for task in left:
                task.cancel()
            loop.run_until_complete(asyncio.gather(*left, return_exceptions=True))
            loop.run_until_complete(loop.shutdown_asyncgens())
            loop.close()

    async def _setup(self) -> None:
        app = web.Application(middlewares=[self._check_host_and_origin])
        app.add_routes([
            web.get("/", self._page("person.html", operator=False)),
            web.get("/operator", self._page("operator.html", operator=True)),
            web.get("/static/{name}", self._static),
            web.get("/favicon.ico", _no_content),
            *self._routes,
        ])
        self._runner = web.AppRunner(app, handle_signals=False, access_log=None)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port)
        await site.start()
        server = getattr(site, "_server", None)
        if server is not None and server.sockets:
            self.port = server.sockets[0].getsockname()[1]

    async def _teardown(self) -> None:
        for close in self._closers:
            await close()
        if self._runner is not None:
            await self._runner.cleanup()

    # ---------------------------------------------------------------- the loop

    def call(self, fn: Callable[..., Any], *args: Any) -> None:
        """Run ``fn(*args)`` on the loop (from any thread); dropped once the loop closed."""
        loop = self._loop
        if loop is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(fn, *args)
            except RuntimeError:  # the loop closed between the check and the call
                pass

    @staticmethod
    async def safe_send(ws: web.WebSocketResponse, payload: str | bytes) -> None:
        try:
            if isinstance(payload, bytes):
                await ws.send_bytes(payload)
            else:
                await ws.send_str(payload)
        except (ConnectionError, RuntimeError) as exc:
            log.debug("GUI client went away: %s", exc)

    # ---------------------------------------------------------------------- HTTP

    def _host_allowed(self, name: str | None) -> bool:
        return name is not None and (is_loopback(name) or name.lower() in self.allowed_hosts)

    @web.middleware
    async def _check_host_and_origin(self, request: web.Request, handler: Any) -> Any:
        """DNS rebinding and cross-origin pages: refused before any handler runs."""
        host = request.headers.get("Host", "")
        if not self._host_allowed(_hostname(host)):
            raise web.HTTPForbidden(text=f"Host {host[:100]!r} is not a name of this GUI "
                                         "(loopback, or [gui] allowed_hosts)")
        origin = request.headers.get("Origin")
        if origin is not None:
            parts = urlsplit(origin) if origin.isascii() else None
            if (parts is None or parts.scheme not in ("http", "https")
                    or parts.netloc.lower() != host.lower()):
                raise web.HTTPForbidden(text=f"cross-origin request from {origin[:100]!r}")
        return await handler(request)

    @staticmethod
    def holds(request: web.Request, token: str) -> bool:
        given = request.query.get("token") or request.headers.get("X-Errloop-Token", "")
        return hmac.compare_digest(given.encode(), token.encode())

    def authorised(self, request: web.Request) -> bool:
        """The request carries the operator's token."""
        return self.holds(request, self.token)

    def _page(self, name: str, operator: bool) -> Callable[[web.Request], Any]:
        async def handler(request: web.Request) -> web.StreamResponse:
            if operator and not self.authorised(request):
                raise web.HTTPUnauthorized(text="operator's view: add ?token=<the token "
                                                "printed when the session started>")
            return web.Response(text=read_static(name), content_type="text/html",
                                headers=_PAGE_HEADERS)

        return handler

    async def _static(self, request: web.Request) -> web.StreamResponse:
        name = request.match_info["name"]
        if name not in self._static_names:  # only the shipped files: no path is ever built
            raise web.HTTPNotFound()
        return web.Response(text=read_static(name),
                            content_type=_STATIC_TYPES[name[name.rfind("."):]],
                            headers=_PAGE_HEADERS)

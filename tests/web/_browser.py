"""The browser tests' world: a real gateway (uvicorn on port 0, SQLite) on an event loop in a
background thread, simulated nodes streaming to it through the real node client, and
Debian's Chromium driven by Playwright (the sync API, on the test's own thread).

The gateway's loop lives in its own thread because Playwright's sync API cannot run inside
a running asyncio loop; :meth:`Gateway.call` runs a coroutine there and waits for it.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import threading
import time
from collections.abc import Coroutine, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

from playwright.sync_api import Browser, ConsoleMessage, Page, sync_playwright

from api._gateway import Running, running_gateway
from lidar_ips.credentials import Role
from lidar_ips.ingest.node_client import NodeClient, NodeClientConfig
from lidar_ips.ingest.sim_source import simulated_node_chunks
from lidar_ips.sim.scenes import build_scene
from lidar_ips.site_document import site_to_document

T = TypeVar("T")
ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = ROOT / "build" / "test-artifacts"
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
SEED = 3
SITE = build_scene("paper-room", seed=SEED, variant="nominal").site


async def _subscribers(gw: Running) -> int:
    return gw.gateway.hub.subscribers


class Gateway:
    """A running gateway with one key per role and the paper room as site ``paper-room``.

    :meth:`stop_server` and :meth:`start_server` take it down and bring it back on the same
    port and data folder, as a restart of the gateway does (keys, site and poses kept)."""

    def __init__(self, data_dir: Path) -> None:
        self._data_dir = data_dir
        self._serving = threading.Event()
        self._halted = threading.Event()
        self._error: BaseException | None = None
        self.loop: asyncio.AbstractEventLoop | None = None
        self.running: Running | None = None
        self.keys: dict[Role, str] = {}
        self._thread = threading.Thread(target=self._main, name="gateway", daemon=True)
        self._thread.start()
        self._serving.wait(30)
        if self._error is not None:
            raise self._error

    def _main(self) -> None:
        try:
            asyncio.run(self._serve())
        except BaseException as exc:  # reported to the test thread
            self._error = exc
            self._serving.set()
            self._halted.set()

    async def _serve(self) -> None:
        self.loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        self._down = asyncio.Event()  # stop serving until _up
        self._up = asyncio.Event()
        port, first = 0, True
        while True:
            async with running_gateway(self._data_dir, port=port) as gw:
                self.running = gw
                port = int(gw.base.rsplit(":", 1)[1])  # a restart serves where the page looks
                if first:
                    for role in Role:
                        self.keys[role] = await gw.add_key(role, name=f"{role.name}-key")
                    await gw.add_site(SITE)
                    first = False
                self._halted.clear()
                self._serving.set()
                await _first_of(self._stop, self._down)
            self._serving.clear()
            self._halted.set()
            if self._stop.is_set():
                return
            await _first_of(self._stop, self._up)
            if self._stop.is_set():
                return
            self._down.clear()
            self._up.clear()

    def stop_server(self) -> None:
        """Shut the gateway down (its sockets close, its port refuses); returns once it is."""
        assert self.loop is not None
        self.loop.call_soon_threadsafe(self._down.set)
        if not self._halted.wait(30):
            raise TimeoutError("the gateway did not stop")

    def start_server(self) -> None:
        """Serve again after :meth:`stop_server`, on the same port; returns once it does."""
        assert self.loop is not None
        self.loop.call_soon_threadsafe(self._up.set)
        if not self._serving.wait(30):
            raise TimeoutError("the gateway did not start again")

    def wait_subscribed(self, timeout: float = 15) -> None:
        """Return once the push hub has a subscriber (the page's socket, as the server sees it).

        The page says "live" when its socket opens; the server subscribes it only after
        checking the ticket, so a message published in between reaches no one. A test that
        publishes right after a (re)connection waits for this first."""
        assert self.loop is not None and self.running is not None
        deadline = time.monotonic() + timeout
        while self.call(_subscribers(self.running)) == 0:
            if time.monotonic() > deadline:
                raise TimeoutError("no push subscriber")
            time.sleep(0.02)

    def publish(self, *messages: dict[str, Any]) -> None:
        """Offer ``messages`` to the push hub's subscribers (the page's socket), on its loop,
        in one callback: they go out in one batch, never split by the sender's pacing."""
        assert self.loop is not None and self.running is not None
        hub = self.running.gateway.hub

        def offer() -> None:
            for m in messages:
                hub.publish(m)

        self.loop.call_soon_threadsafe(offer)

    @property
    def base(self) -> str:
        assert self.running is not None
        return self.running.base

    def call(self, coro: Coroutine[Any, Any, T], timeout: float = 60) -> T:
        """Run ``coro`` on the gateway's loop and return its result."""
        assert self.loop is not None
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    def spawn(self, coro: Coroutine[Any, Any, T]) -> concurrent.futures.Future[T]:
        assert self.loop is not None
        return asyncio.run_coroutine_threadsafe(coro, self.loop)

    def add_node(self, name: str) -> str:
        """Register ``name`` on ``paper-room``; its stream token."""
        assert self.running is not None
        return self.call(self.running.add_node(name, "paper-room"))

    def stream(
        self, name: str, token: str, path: str, seconds: float, boot_id: int | None = None
    ) -> concurrent.futures.Future[Any]:
        """A simulated node walking ``path`` for ``seconds`` in real time (the real client)."""
        assert self.running is not None
        client = NodeClient(NodeClientConfig(self.running.ws, name, token, boot_id=boot_id))
        source = simulated_node_chunks(
            "paper-room", name, path, SEED, seconds=seconds, realtime=True, scene_node="cart-1"
        )
        return self.spawn(client.run(source))

    def close(self) -> None:
        if self.loop is not None:
            self.loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(30)


async def _first_of(*events: asyncio.Event) -> None:
    waits = [asyncio.create_task(e.wait()) for e in events]
    try:
        await asyncio.wait(waits, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for w in waits:
            w.cancel()


def site_document() -> dict[str, Any]:
    doc = site_to_document(SITE)
    doc["nodes"] = []
    return doc


@contextmanager
def chromium() -> Iterator[Browser]:
    """Debian's Chromium, headless (never a downloaded browser)."""
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        try:
            yield browser
        finally:
            browser.close()


class Console:
    """Every console error and uncaught exception of a page (the tests fail on any)."""

    def __init__(self, page: Page) -> None:
        self.errors: list[str] = []
        self.allowed: list[str] = []
        page.on("console", self._console)
        page.on("pageerror", lambda exc: self.errors.append(f"uncaught: {exc}"))

    def _console(self, msg: ConsoleMessage) -> None:
        if msg.type == "error" and not any(a in msg.text for a in self.allowed):
            self.errors.append(f"{msg.text} ({msg.location.get('url', '')})")


def sign_in(page: Page, base: str, key: str) -> None:
    page.goto(base + "/")
    page.fill("#key", key)
    page.click("#signin-form button[type=submit]")
    page.wait_for_function("() => window.lips && window.lips.site !== null")


def shot(page: Page, name: str) -> Path:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    path = ARTIFACTS / f"{name}.png"
    page.screenshot(path=str(path))
    return path

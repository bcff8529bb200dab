"""The floor-plan page under load: N nodes at R Hz pushed to a real browser.

The real gateway (uvicorn on a free port, SQLite in a temporary folder) serves the page; an
engine-free stream publishes synthetic poses of N nodes walking circles in the paper room
straight onto its push hub (so the browser's side is measured, not the positioning), and
Debian's Chromium (headless, Playwright) shows them at 1280x720 on the Map view.

Printed: the frame time (from the frame's start to the end of its rendering: every
animation-frame callback, style, layout, paint and the commit to the compositor; a task
posted from the frame runs after them), its median and p95 (target p95 < 16 ms, the 60 Hz
budget), the page's own drawing per frame (Plan._frame), how often the live layer's worker
painted (it rasterises on its own thread), the time spent handling socket messages per
second, the frame intervals and the poses the page received per second.

    .venv/bin/python benchmarks/browser.py [--nodes 100] [--hz 6] [--seconds 10]
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import tempfile
import threading
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import uvicorn

from lidar_ips.api.app import create_app
from lidar_ips.credentials import Role, new_api_key
from lidar_ips.sim.scenes import build_scene
from lidar_ips.storage import repository as repo

CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run",
]  # fmt: skip

MEASURE_JS = """() => {
  const b = window.__bench = {frames: [], draw: [], intervals: [], handleMs: 0, poses: 0};
  const plan = window.lips.plan, live = window.lips.live;
  const draw = plan._frame.bind(plan);
  plan._frame = () => { const t = performance.now(); draw(); b.draw.push(performance.now() - t); };
  const handle = live.handle.bind(live);
  live.handle = (msgs) => {
    const t = performance.now(); handle(msgs); b.handleMs += performance.now() - t;
    b.poses += msgs.length;
  };
  const mc = new MessageChannel();
  mc.port1.onmessage = (ev) => b.frames.push(performance.now() - ev.data);
  let last = null;
  const loop = (ts) => {
    if (last !== null) b.intervals.push(ts - last);
    last = ts;
    mc.port2.postMessage(ts);
    if (!b.stop) requestAnimationFrame(loop);
  };
  requestAnimationFrame(loop);
}"""


class Gateway:
    """The gateway on a loop in a background thread (Playwright's sync API needs this one)."""

    def __init__(self, data_dir: Path) -> None:
        from lidar_ips.settings import load_settings

        self.settings = load_settings(environ={}, data_dir=data_dir, port=0, workers=1)
        self.ready = threading.Event()
        self.key = ""
        self.base = ""
        self.thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True)
        self.thread.start()
        if not self.ready.wait(60):
            raise RuntimeError("the gateway did not start")

    async def _main(self) -> None:
        app = create_app(self.settings)
        config = uvicorn.Config(app, host="127.0.0.1", port=0, log_level="warning", lifespan="on")
        server = uvicorn.Server(config)
        task = asyncio.create_task(server.serve())
        while not server.started:
            await asyncio.sleep(0.01)
        self.base = f"http://127.0.0.1:{server.servers[0].sockets[0].getsockname()[1]}"
        gw = app.state.gateway
        k = new_api_key()
        async with gw.sessions() as db:
            await repo.import_site(db, build_scene("paper-room", seed=3).site)
            await repo.create_api_key(
                db, name="bench", prefix=k.key_id, key_hash=k.digest, role=Role.viewer.name
            )
            await db.commit()
        self.key = k.secret
        self.gw = gw
        self.loop = asyncio.get_running_loop()
        self.stop = asyncio.Event()
        self.ready.set()
        await self.stop.wait()
        server.should_exit = True
        await task

    async def stream(self, nodes: int, hz: float, seconds: float) -> int:
        """Publish poses of ``nodes`` walkers, each at ``hz``, for ``seconds``; how many."""
        rng = np.random.default_rng(1)
        centre = rng.uniform([1500, 1500], [4500, 6000], size=(nodes, 2))
        radius = rng.uniform(300, 1200, size=nodes)
        speed = rng.uniform(0.3, 1.0, size=nodes)  # rad/s
        phase = rng.uniform(0, 2 * math.pi, size=nodes)
        tick = 1 / 60
        per_tick = nodes * hz * tick  # poses per tick, spread so each node keeps its rate
        t0 = time.monotonic()
        sent, owed, rev = 0, 0.0, 0
        while time.monotonic() - t0 < seconds:
            owed += per_tick
            now = time.monotonic() - t0
            stamp = datetime.now(UTC).isoformat().replace("+00:00", "Z")
            while owed >= 1:
                i = sent % nodes
                a = phase[i] + speed[i] * now
                self.gw.hub.publish({
                    "type": "pose", "node": f"n{i:03d}", "site": "paper-room", "t": stamp,
                    "t_us": int(time.time() * 1e6), "revolution": rev,
                    "x_mm": float(centre[i, 0] + radius[i] * math.cos(a)),
                    "y_mm": float(centre[i, 1] + radius[i] * math.sin(a)),
                    "heading_deg": float(math.degrees(a) + 90), "sigma_mm": 25.0,
                    "cov_mm2": [900.0, 120.0, 400.0], "refs_used": ["A", "B", "C"],
                    "quality": "ok",
                })  # fmt: skip
                sent += 1
                owed -= 1
                if i == nodes - 1:
                    rev += 1
            await asyncio.sleep(tick)
        return sent

    def close(self) -> None:
        self.loop.call_soon_threadsafe(self.stop.set)
        self.thread.join(30)


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


def main(argv: list[str] | None = None) -> int:
    from playwright.sync_api import sync_playwright

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nodes", type=int, default=100)
    ap.add_argument("--hz", type=float, default=6.0)
    ap.add_argument("--seconds", type=float, default=10.0, help="measured time (after 3 s warm-up)")
    ap.add_argument(
        "--css",
        default="",
        help="extra CSS for the page, to find where the time goes (e.g. '.trail{display:none}')",
    )
    ap.add_argument(
        "--js",
        default="",
        help="a script run in the page before measuring, to find where the time goes (e.g."
        " 'CanvasRenderingContext2D.prototype.drawImage = () => {}' leaves out the labels)",
    )
    ap.add_argument(
        "--no-worker",
        action="store_true",
        help="paint the live layer on the page's main thread, as in a browser without"
        " OffscreenCanvas",
    )
    ap.add_argument(
        "--trace",
        type=Path,
        default=None,
        help="write a Chromium trace of the measured time here (chrome://tracing, Perfetto)",
    )
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        gw = Gateway(Path(tmp))
        try:
            with sync_playwright() as p:
                browser = p.chromium.launch(
                    executable_path="/usr/bin/chromium", headless=True, args=CHROMIUM_ARGS
                )
                page = browser.new_page(viewport={"width": 1280, "height": 720})
                errors: list[str] = []
                page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
                if args.no_worker:
                    page.add_init_script(
                        "delete HTMLCanvasElement.prototype.transferControlToOffscreen"
                    )
                page.goto(gw.base + "/")
                page.fill("#key", gw.key)
                page.click("#signin-form button[type=submit]")
                page.wait_for_function("() => window.lips && window.lips.site !== null")
                page.wait_for_function(
                    "() => document.querySelector('#conn').textContent === 'live'"
                )
                feed = asyncio.run_coroutine_threadsafe(
                    gw.stream(args.nodes, args.hz, args.seconds + 3), gw.loop
                )
                if args.css:
                    page.add_style_tag(content=args.css)
                if args.js:
                    page.add_script_tag(content=args.js)
                time.sleep(3)  # warm-up: every node appears, trails fill
                if args.trace:
                    browser.start_tracing(page=page, path=args.trace, screenshots=False)
                page.evaluate(MEASURE_JS)
                painter0 = page.evaluate("() => window.lips.live.painter.stats()")
                t0 = time.monotonic()
                sent = feed.result(args.seconds + 30)
                measured_s = time.monotonic() - t0
                if args.trace:
                    browser.stop_tracing()
                b: dict[str, Any] = page.evaluate(
                    "() => { window.__bench.stop = true; return window.__bench; }"
                )
                painter1 = page.evaluate("() => window.lips.live.painter.stats()")
                shown = page.evaluate("() => Object.keys(window.lips.live.drawn()).length")
                browser.close()
        finally:
            gw.close()
    frames, draw, iv = b["frames"], b["draw"], b["intervals"]
    slow = sum(1 for v in iv if v > 25)
    print(
        f"browser benchmark: {args.nodes} nodes at {args.hz:g} Hz, {measured_s:.1f} s measured,"
        " 1280x720, Chromium headless"
    )
    print(
        f"  poses published {sent} ({sent / (measured_s + 3):.0f}/s); page received"
        f" {b['poses'] / measured_s:.0f}/s; markers on the plan: {shown}"
    )
    print(
        f"  frame time (callbacks + style + layout + paint): median {pct(frames, 50):.2f} ms,"
        f" p95 {pct(frames, 95):.2f} ms, max {max(frames):.2f} ms over {len(frames)} frames"
        "  [target p95 < 16 ms]"
    )
    print(
        f"  page drawing per frame (Plan._frame): median {pct(draw, 50):.2f} ms,"
        f" p95 {pct(draw, 95):.2f} ms"
    )
    if painter1.get("offscreen"):
        paints = painter1["paints"] - painter0["paints"]
        print(
            f"  live layer, in its worker: {paints / measured_s:.0f} paints/s,"
            f" {(painter1['paintMs'] - painter0['paintMs']) / max(paints, 1):.2f} ms of drawing"
            " calls each (its rasterising is on the worker's thread, not in the frame time)"
        )
    else:
        print("  live layer painted on the page's main thread (no OffscreenCanvas)")
    print(f"  socket message handling: {b['handleMs'] / measured_s:.1f} ms per second")
    print(
        f"  frame interval: median {pct(iv, 50):.1f} ms, p95 {pct(iv, 95):.1f} ms;"
        f" frames over 25 ms apart: {slow}"
    )
    print(f"  load average while measured: {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    if errors:
        print(f"  console errors: {errors[:3]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The floor-plan page in a real browser (Debian's Chromium through Playwright) against the
real gateway with simulated nodes: sign-in, the plan to scale, live markers where the REST
API says, the calibration wizard, history replay, the plan image, what a viewer cannot do.
Every test fails on any console error or uncaught exception of the page."""

from __future__ import annotations

import math
import struct
import time
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from playwright.sync_api import Browser, Page

from lidar_ips.credentials import Role

from ._browser import Console, Gateway, chromium, shot, sign_in

# The view every geometric check uses: 0.08 px/mm, the site origin at (40, 660) px.
S, OX, OY = 0.08, 40.0, 660.0


@pytest.fixture(scope="module")
def gateway(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Gateway]:
    gw = Gateway(tmp_path_factory.mktemp("web"))
    try:
        yield gw
    finally:
        gw.close()


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    with chromium() as b:
        yield b


@pytest.fixture
def page(browser: Browser) -> Iterator[tuple[Page, Console]]:
    context = browser.new_context(viewport={"width": 1280, "height": 720})
    pg = context.new_page()
    console = Console(pg)
    try:
        yield pg, console
    finally:
        context.close()
    assert not console.errors, console.errors


def rest(gw: Gateway, path: str, role: Role = Role.admin) -> Any:
    r = httpx.get(f"{gw.base}/api/v1{path}", headers={"Authorization": f"Bearer {gw.keys[role]}"})
    r.raise_for_status()
    return r.json()


def set_view(pg: Page) -> tuple[float, float]:
    """Put the plan at the tests' view; the plan's page offset (left, top) in px."""
    pg.evaluate(f"() => window.lips.plan.setView({S}, {OX}, {OY})")
    frames(pg)
    box = pg.locator("#plan").bounding_box()
    assert box is not None
    return box["x"], box["y"]


def frames(pg: Page, n: int = 2) -> None:
    pg.evaluate(
        "n => new Promise(r => { const f = k => k ? requestAnimationFrame(() => f(k - 1)) : r();"
        " f(n); })",
        n,
    )


def centre(pg: Page, selector: str) -> tuple[float, float]:
    box = pg.locator(selector).first.bounding_box()
    assert box is not None, selector
    return box["x"] + box["width"] / 2, box["y"] + box["height"] / 2


def expected(origin: tuple[float, float], x_mm: float, y_mm: float) -> tuple[float, float]:
    return origin[0] + OX + S * x_mm, origin[1] + OY - S * y_mm


def test_signs_in_and_draws_the_site_to_scale(gateway: Gateway, page: tuple[Page, Console]) -> None:
    pg, _ = page
    sign_in(pg, gateway.base, gateway.keys[Role.admin])
    assert pg.locator("#who").inner_text() == "admin-key · admin"
    origin = set_view(pg)
    refs = rest(gateway, "/sites/paper-room/references")
    assert len(refs) == 3
    for r in refs:
        got = centre(pg, f".ref[data-id='{r['id']}'] .halo")
        want = expected(origin, r["x_mm"], r["y_mm"])
        assert abs(got[0] - want[0]) < 1 and abs(got[1] - want[1]) < 1, (r["id"], got, want)
    site = rest(gateway, "/sites/paper-room")
    for c in site["calibration_points"]:
        got = centre(pg, f".cal[data-id='{c['id']}'] .halo")
        want = expected(origin, c["x_mm"], c["y_mm"])
        assert abs(got[0] - want[0]) < 1 and abs(got[1] - want[1]) < 1, (c["id"], got, want)
    bar = pg.locator(".scalebar")
    assert float(bar.get_attribute("data-px") or 0) == pytest.approx(
        S * float(bar.get_attribute("data-mm") or 0)
    )
    pg.click("#fit")
    frames(pg)
    shot(pg, "plan-fit")


def test_a_wrong_key_is_refused_with_a_message(
    gateway: Gateway, page: tuple[Page, Console]
) -> None:
    pg, console = page
    console.allowed.append("status of 401")  # the browser logs the refused request itself
    pg.goto(gateway.base + "/")
    pg.fill("#key", "lips_key_nothing_like_a_key")
    pg.click("#signin-form button[type=submit]")
    pg.wait_for_selector("#signin-error:not(:empty)")
    assert "401" in pg.locator("#signin-error").inner_text()


def drawn(pg: Page) -> dict[str, dict[str, Any]]:
    """What the live canvas drew in its last frame, per node: page x, y (px), stale,
    following, badge (the markers are canvas pixels, not elements)."""
    result: dict[str, dict[str, Any]] = pg.evaluate("() => window.lips.live.drawn()")
    return result


def canvas_pixel(pg: Page, x: float, y: float) -> list[int]:
    """The live canvas's RGBA at page pixel (x, y), as painted (by the layer's worker)."""
    result: list[int] = pg.evaluate("([x, y]) => window.lips.live.pixelAt(x, y)", [x, y])
    return result


STALE_GREY = [0x98, 0xA2, 0xB3, 255]  # --stale: the dot of a stopped node


def on_page(pg: Page, x_mm: float, y_mm: float) -> tuple[float, float]:
    """Where the plan's current view puts site point (x, y) mm, in page pixels."""
    view = pg.evaluate("() => { const p = window.lips.plan; return [p.s, p.ox, p.oy]; }")
    box = pg.locator("#plan").bounding_box()
    assert box is not None
    return box["x"] + view[1] + view[0] * x_mm, box["y"] + view[2] - view[0] * y_mm


def check_markers(pg: Page, want_mm: dict[str, tuple[float, float]]) -> None:
    """Each node drawn (by the hook and in the canvas's pixels) within a pixel of where the
    plan's current view puts its site position."""
    shown = drawn(pg)
    view = pg.evaluate("() => { const p = window.lips.plan; return [p.s, p.ox, p.oy]; }")
    for name, (x_mm, y_mm) in want_mm.items():
        want = on_page(pg, x_mm, y_mm)
        got = shown[name]["x"], shown[name]["y"]
        assert abs(got[0] - want[0]) <= 1 and abs(got[1] - want[1]) <= 1, (name, view, got, want)
        # and the canvas really has the greyed dot there (not just the hook's word for it)
        assert canvas_pixel(pg, *want) == STALE_GREY, (name, view, canvas_pixel(pg, *want))


def test_live_markers_match_the_latest_pose(gateway: Gateway, page: tuple[Page, Console]) -> None:
    pg, _ = page
    walks = {"cart-1": "loop:N,L,G,H", "cart-2": "loop:K,J,I,M", "cart-3": "loop:D,G,L,N,H"}
    streams = {n: gateway.stream(n, gateway.add_node(n), p, 7.0) for n, p in walks.items()}
    sign_in(pg, gateway.base, gateway.keys[Role.operator])
    pg.wait_for_function(
        "() => [...window.lips.live.nodes.values()].filter(n => n.fix && !n.stale).length === 3",
        timeout=20000,
    )
    time.sleep(1.5)  # a few trail points
    shot(pg, "live-map")
    # Following from the list: the followed node stays at the plan's centre, at any zoom.
    pg.click("#node-list li[data-node='cart-1']")
    pg.click("#zoom-in")
    time.sleep(1.0)
    now = drawn(pg)
    assert now["cart-1"]["following"] and sum(d["following"] for d in now.values()) == 1
    box = pg.locator("#plan").bounding_box()
    assert box is not None
    mid = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    assert abs(now["cart-1"]["x"] - mid[0]) <= 1 and abs(now["cart-1"]["y"] - mid[1]) <= 1
    assert "following" in (pg.get_attribute("#node-list li[data-node='cart-1']", "class") or "")
    shot(pg, "live-map-following")
    for f in streams.values():
        f.result(30)
    pg.wait_for_function("() => window.lips.live.drawn()['cart-1']?.stale === true")
    # A tap on a node on the plan follows it; a second tap lets it go.
    pg.click("#fit")
    frames(pg)
    cart2 = drawn(pg)["cart-2"]
    pg.mouse.click(cart2["x"], cart2["y"])
    frames(pg)
    assert pg.evaluate("() => window.lips.live.following") == "cart-2"
    assert drawn(pg)["cart-2"]["following"]
    cart2 = drawn(pg)["cart-2"]
    pg.mouse.click(cart2["x"], cart2["y"])
    assert pg.evaluate("() => window.lips.live.following") is None
    time.sleep(0.5)  # the writer's interval: the last poses stored
    latest = {p["node"]: p for p in rest(gateway, "/poses/latest?site=paper-room")}
    want = {n: (latest[n]["x_mm"], latest[n]["y_mm"]) for n in walks}
    assert all(x is not None for x, _ in want.values())
    set_view(pg)
    check_markers(pg, want)
    assert drawn(pg)["cart-1"]["badge"] == "offline"
    # Zoomed in 2.5 times and panned, the nodes' middle off the plan's centre.
    xs, ys = [x for x, _ in want.values()], [y for _, y in want.values()]
    cx, cy = (min(xs) + max(xs)) / 2, (min(ys) + max(ys)) / 2
    s2 = 2.5 * S
    pg.evaluate(
        "([s, cx, cy]) => { const p = window.lips.plan;"
        " p.setView(s, 0.55 * p.width - s * cx, 0.6 * p.height + s * cy); }",
        [s2, cx, cy],
    )
    frames(pg)
    check_markers(pg, want)
    shot(pg, "live-map-stale")


@pytest.mark.parametrize("painter", ["worker", "page"])
def test_markers_are_sharp_and_exact_on_a_high_dpi_screen(
    gateway: Gateway, browser: Browser, painter: str
) -> None:
    """On a screen of 2 device pixels per CSS pixel, painted by the layer's worker and, as in
    a browser that cannot hand a canvas to a worker, by the page itself."""
    node = f"dpi-{painter}"
    gateway.stream(node, gateway.add_node(node), "static:G", 3.0).result(30)
    time.sleep(0.5)
    context = browser.new_context(viewport={"width": 1280, "height": 720}, device_scale_factor=2)
    if painter == "page":
        context.add_init_script("delete HTMLCanvasElement.prototype.transferControlToOffscreen")
    pg = context.new_page()
    console = Console(pg)
    try:
        sign_in(pg, gateway.base, gateway.keys[Role.viewer])
        assert pg.evaluate("() => window.lips.plan.offscreen") == (painter == "worker")
        latest = {p["node"]: p for p in rest(gateway, "/poses/latest?site=paper-room")}
        set_view(pg)
        size = pg.evaluate(
            "() => { const c = document.getElementById('plan-live'),"
            " r = c.getBoundingClientRect(), p = window.lips.plan;"
            " return [p.bitmapW, p.bitmapH, r.width, r.height, c.width, c.height]; }"
        )
        assert size[4:] == size[:2]  # the canvas has the bitmap the plan sized for it
        # a bitmap pixel per device pixel (the CSS box may end on a half pixel)
        assert abs(size[0] - 2 * size[2]) <= 0.5 and abs(size[1] - 2 * size[3]) <= 0.5, size
        check_markers(pg, {node: (latest[node]["x_mm"], latest[node]["y_mm"])})
        shot(pg, f"live-map-dpr2-{painter}")
    finally:
        context.close()
    assert not console.errors, console.errors


def check_live_ranges(pg: Page, gateway: Gateway) -> None:
    """The wizard's live table and progress bar show what the run's status says (the node
    has stopped, so the figures settle once the writer has stored its last ranges)."""
    time.sleep(0.6)  # the writer's interval
    run = next(
        r for r in rest(gateway, "/sites/paper-room/calibration-runs") if r["status"] == "running"
    )
    point = next(p for p in run["points"] if p["point"] == run["current_point"])
    assert point["references"], point
    counts = {r["ref"]: r["ranges"] for r in point["references"]}
    pg.wait_for_function(
        "want => Object.entries(want).every(([ref, n]) =>"
        " document.querySelector(`#cal-live tr[data-ref='${ref}'] .n`)?.textContent === String(n))",
        arg=counts,
    )
    for r in point["references"]:
        row = pg.locator(f"#cal-live tr[data-ref='{r['ref']}']")
        assert float(row.locator(".range").inner_text()) == pytest.approx(r["range_mm"], abs=0.051)
        assert float(row.locator(".residual").inner_text()) == pytest.approx(
            r["residual_mm"], abs=0.051
        )
        assert float(row.locator(".expected").inner_text()) == pytest.approx(
            r["expected_mm"], abs=0.051
        )
    bar = pg.locator(".progress[role=progressbar]")
    target = int(bar.get_attribute("aria-valuemax") or 0)
    assert target == 10
    assert bar.get_attribute("aria-valuenow") == str(min(point["scans"], target))


def test_calibration_wizard_runs_to_an_applied_result(
    gateway: Gateway, page: tuple[Page, Console]
) -> None:
    pg, _ = page
    token = gateway.add_node("cal-1")
    sign_in(pg, gateway.base, gateway.keys[Role.operator])
    pg.click("#tabs button[data-view=calibration]")
    pg.select_option("#cal-node", "cal-1")
    pg.select_option("#cal-point", "M")
    pg.fill("#cal-target", "10")
    pg.click("#cal-start")
    pg.wait_for_selector("#cal-count", state="attached")
    for boot, point in enumerate(("M", "N", "J"), 1):
        if point != "M":
            # Between stands, once the writer has stored the last ranges: on SQLite a request
            # that writes while the writer commits can fail with "database is locked" (a
            # gateway issue reported with this page, not the page's).
            time.sleep(1.0)
            pg.select_option("#cal-next-point", point)
            pg.click("#cal-move")
            pg.wait_for_function(
                f"() => document.querySelector('#cal-current').textContent.endsWith('{point}')"
            )
        gateway.stream("cal-1", token, f"static:{point}", 3.0, boot_id=boot).result(30)
        pg.wait_for_function(
            "() => /^[1-9]/.test(document.querySelector('#cal-count').textContent)", timeout=5000
        )
        if point == "M":
            check_live_ranges(pg, gateway)
            shot(pg, "wizard-collecting")
    time.sleep(0.5)  # the last ranges stored
    pg.click("#cal-finish")
    pg.wait_for_selector("#cal-points tbody tr", timeout=30000)
    assert pg.locator("#cal-points tbody tr").count() == 3
    assert pg.locator("#cal-refs tbody tr").count() == 3
    pg.click("#cal-apply")
    pg.wait_for_function(
        "() => document.querySelector('#cal-applied').textContent.includes('is in force')"
    )
    site = rest(gateway, "/sites/paper-room")
    assert site["calibration_in_force"] is not None
    assert f"#{site['calibration_in_force']}" in pg.locator("#cal-in-force").inner_text()
    # The report: before and after per point, bias and residual per reference, as numbers.
    for row in pg.locator("#cal-points tbody tr").all():
        cells = row.locator("td").all_inner_texts()
        assert float(cells[2]) >= 0 and float(cells[3]) >= 0, cells
    for row in pg.locator("#cal-refs tbody tr").all():
        cells = row.locator("td").all_inner_texts()
        bias, rms = float(cells[1]), float(cells[2])  # both shown as numbers
        assert abs(bias) < 200 and 0 <= rms < 200, cells
    # The plan shows the applied result: the references it moves by more than 10 mm are
    # ringed, with how far in their tooltip.
    cal = rest(gateway, f"/sites/paper-room/calibrations/{site['calibration_in_force']}")
    moved = {
        r["id"]: math.hypot(r["xy"][0] - r["surveyed_xy"][0], r["xy"][1] - r["surveyed_xy"][1])
        for r in cal["document"]["references"]
    }
    ringed = sorted(i for i, mm in moved.items() if mm > 10)
    assert ringed  # the simulated room's survey is off by a few cm: the fit moves something
    pg.wait_for_function(
        "ids => [...document.querySelectorAll('.ref.moved')].map((g) => g.dataset.id).sort()"
        ".join() === ids.join()",
        arg=ringed,
    )
    for i in ringed:
        tip = pg.locator(f".ref[data-id='{i}'] title").text_content() or ""
        assert f"moves it by {math.floor(moved[i] + 0.5)} mm" in tip, tip  # JS Math.round
    shot(pg, "wizard-report")


def test_replay_plays_the_stored_poses(gateway: Gateway, page: tuple[Page, Console]) -> None:
    pg, _ = page
    gateway.stream("hist-1", gateway.add_node("hist-1"), "loop:N,L,G,H", 5.0).result(30)
    time.sleep(0.5)
    stored = rest(gateway, "/nodes/hist-1/poses?limit=10000")["poses"]
    fixes = [p for p in stored if p["x_mm"] is not None]
    assert len(fixes) > 5
    sign_in(pg, gateway.base, gateway.keys[Role.viewer])
    pg.click("#tabs button[data-view=history]")
    pg.select_option("#hist-node", "hist-1")
    pg.click("#hist-load")
    pg.wait_for_function("() => document.querySelector('#hist-info').textContent.length > 0")
    assert pg.locator("#hist-info").inner_text().startswith(f"{len(stored)} poses")
    origin = set_view(pg)
    assert pg.locator("#replay-marker").get_attribute("data-index") == "0"
    pg.select_option("#hist-speed", "10")
    pg.click("#hist-play")
    pg.wait_for_function("() => Number(document.querySelector('#replay-marker').dataset.index) > 0")
    pg.wait_for_function("() => document.querySelector('#hist-play').textContent === 'Play'")
    assert pg.locator("#replay-marker").get_attribute("data-index") == str(len(fixes) - 1)
    got = centre(pg, "#replay-marker")
    want = expected(origin, fixes[-1]["x_mm"], fixes[-1]["y_mm"])
    assert abs(got[0] - want[0]) <= 1 and abs(got[1] - want[1]) <= 1
    pg.click("#fit")
    frames(pg)
    shot(pg, "replay")


def _png(width: int, height: int) -> bytes:
    """A grey PNG with a dark frame (what a scanned floor plan looks like, roughly)."""
    rows = b""
    for y in range(height):
        row = bytes(
            40 if x < 3 or y < 3 or x >= width - 3 or y >= height - 3 else 220 for x in range(width)
        )
        rows += b"\0" + row

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
        )

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(rows))
        + chunk(b"IEND", b"")
    )


def test_a_plan_image_is_placed_by_two_points(
    gateway: Gateway, page: tuple[Page, Console], tmp_path: Path
) -> None:
    pg, _ = page
    image = tmp_path / "plan.png"
    image.write_bytes(_png(300, 400))
    sign_in(pg, gateway.base, gateway.keys[Role.operator])
    pg.click("#tabs button[data-view=setup]")
    pg.set_input_files("#plan-image-file", str(image))
    pg.wait_for_function(
        "() => document.querySelector('#plan-image-status').textContent.includes('300 × 400')"
    )
    origin = set_view(pg)
    # Pick image pixels (0, 400) and (300, 400) (the bottom corners) where the page shows them.
    m = pg.evaluate("() => JSON.parse(localStorage.getItem('lidar-ips.plan-image.paper-room')).m")

    def screen_of(u: float, v: float) -> tuple[float, float]:
        x, y = m[0] * u + m[2] * v + m[4], m[1] * u + m[3] * v + m[5]
        return expected(origin, x, y)

    for n, (u, v) in ((1, (0, 400)), (2, (300, 400)), (3, (0, 0))):
        pg.click(f"#plan-image-pick{n}")
        pg.mouse.click(*screen_of(u, v))
    # The plan's bottom edge is 6000 mm long, from (0, 0) along +x; its left edge 8000 mm.
    pg.fill("#plan-image-distance", "6000")
    pg.fill("#plan-image-x1", "0")
    pg.fill("#plan-image-y1", "0")
    pg.fill("#plan-image-bearing", "0")
    pg.click("#plan-image-place")
    placed = pg.evaluate(
        "() => JSON.parse(localStorage.getItem('lidar-ips.plan-image.paper-room')).m"
    )
    assert placed[0] == pytest.approx(20, rel=0.01) and placed[3] == pytest.approx(-20, rel=0.01)
    assert placed[4] == pytest.approx(0, abs=30) and placed[5] == pytest.approx(8000, abs=30)
    pg.fill("#plan-image-check", "8000")
    pg.click("#plan-image-verify")
    assert (
        abs(float(pg.locator("#plan-image-status").get_attribute("data-check-error-mm") or 1e9))
        < 60
    )
    # The image itself is drawn where the placement says: its bottom-left corner at (0, 0).
    frames(pg)
    box = pg.locator(".image image").bounding_box()
    assert box is not None
    want = expected(origin, 0, 0)
    assert abs(box["x"] - want[0]) < 3 and abs(box["y"] + box["height"] - want[1]) < 3
    pg.click("#fit")
    frames(pg)
    shot(pg, "plan-image")
    pg.evaluate("() => localStorage.clear()")


def test_a_viewer_cannot_edit(gateway: Gateway, page: tuple[Page, Console]) -> None:
    pg, _ = page
    sign_in(pg, gateway.base, gateway.keys[Role.viewer])
    pg.click("#tabs button[data-view=setup]")
    pg.wait_for_selector("#create-site")
    assert pg.locator("#create-site").is_disabled()
    assert pg.locator("button:text('Add pole')").is_disabled()
    assert pg.locator("input[aria-label='A x']").is_disabled()
    assert "Needs the operator role" in pg.locator(".why").first.inner_text()
    # Dragging a reference pans the plan instead: the reference stays where it was.
    before = rest(gateway, "/sites/paper-room/references/A")
    a = centre(pg, ".ref[data-id='A'] .halo")
    pg.mouse.move(*a)
    pg.mouse.down()
    pg.mouse.move(a[0] + 80, a[1] - 40, steps=5)
    pg.mouse.up()
    assert rest(gateway, "/sites/paper-room/references/A")["revision"] == before["revision"]
    shot(pg, "viewer-setup")
    pg.click("#tabs button[data-view=calibration]")
    pg.wait_for_selector("#cal-start")
    assert pg.locator("#cal-start").is_disabled()
    pg.click("#tabs button[data-view=nodes]")
    pg.wait_for_selector("#register-node")
    assert pg.locator("#register-node").is_disabled()
    assert "Needs the admin role" in pg.locator(".why").first.inner_text()


def test_a_phone_sized_viewport_shows_the_plan_above_the_panel(
    gateway: Gateway, page: tuple[Page, Console]
) -> None:
    pg, _ = page
    pg.set_viewport_size({"width": 390, "height": 844})
    sign_in(pg, gateway.base, gateway.keys[Role.viewer])
    plan, panel = pg.locator("#plan").bounding_box(), pg.locator("#panel").bounding_box()
    assert plan is not None and panel is not None
    assert (
        plan["width"] == pytest.approx(390, abs=1) and panel["y"] >= plan["y"] + plan["height"] - 1
    )
    assert pg.locator(".ref").count() == 3
    shot(pg, "phone")


def site_at(pg: Page, page_x: float, page_y: float) -> tuple[float, float]:
    """The site point (mm) under page pixel (x, y) in the plan's current view."""
    result: list[float] = pg.evaluate(
        """([x, y]) => { const p = window.lips.plan, r = p.surface.getBoundingClientRect();
          return p.toSite(x - r.left, y - r.top); }""",
        [page_x, page_y],
    )
    return result[0], result[1]


def scale(pg: Page) -> float:
    s: float = pg.evaluate("() => window.lips.plan.s")
    return s


def test_pan_with_the_mouse_and_zoom_with_the_wheel(
    gateway: Gateway, page: tuple[Page, Console]
) -> None:
    pg, _ = page
    sign_in(pg, gateway.base, gateway.keys[Role.viewer])
    origin = set_view(pg)
    # Drag from an empty spot of the plan: the site follows the pointer exactly.
    start = origin[0] + 700, origin[1] + 150
    a0 = centre(pg, ".ref[data-id='A'] .halo")
    pg.mouse.move(*start)
    pg.mouse.down()
    pg.mouse.move(start[0] - 120, start[1] + 60, steps=8)
    pg.mouse.up()
    frames(pg)
    a1 = centre(pg, ".ref[data-id='A'] .halo")
    assert abs(a1[0] - (a0[0] - 120)) <= 1 and abs(a1[1] - (a0[1] + 60)) <= 1, (a0, a1)
    # The wheel zooms about the pointer: the site point under it stays under it.
    at = origin[0] + 300, origin[1] + 250
    pg.mouse.move(*at)
    before, s0 = site_at(pg, *at), scale(pg)
    pg.mouse.wheel(0, -300)  # away from the user: zoom in
    pg.wait_for_function(f"() => window.lips.plan.s > {s0 * 1.2}")
    frames(pg)
    after = site_at(pg, *at)
    assert abs(after[0] - before[0]) * scale(pg) <= 1 and abs(after[1] - before[1]) * scale(pg) <= 1
    s1 = scale(pg)
    pg.mouse.wheel(0, 300)
    pg.wait_for_function(f"() => window.lips.plan.s < {s1 / 1.2}")
    # The scale bar and the grid follow the zoom: the bar is its length at the new scale.
    frames(pg)
    bar = pg.locator(".scalebar")
    assert float(bar.get_attribute("data-px") or 0) == pytest.approx(
        scale(pg) * float(bar.get_attribute("data-mm") or 0)
    )


def test_pan_and_pinch_zoom_by_touch(gateway: Gateway, browser: Browser) -> None:
    context = browser.new_context(viewport={"width": 390, "height": 844}, has_touch=True)
    pg = context.new_page()
    console = Console(pg)
    try:
        sign_in(pg, gateway.base, gateway.keys[Role.viewer])
        frames(pg)
        box = pg.locator("#plan").bounding_box()
        assert box is not None
        cdp = context.new_cdp_session(pg)

        def touch(kind: str, *points: tuple[float, float]) -> None:
            cdp.send(
                "Input.dispatchTouchEvent",
                {
                    "type": kind,
                    "touchPoints": [{"x": x, "y": y, "id": i} for i, (x, y) in enumerate(points)],
                },
            )

        # One finger drags the plan.
        a0 = centre(pg, ".ref[data-id='A'] .halo")
        x, y = box["x"] + 300, box["y"] + 100
        touch("touchStart", (x, y))
        for k in range(1, 9):
            touch("touchMove", (x - 10 * k, y + 5 * k))
        touch("touchEnd")
        frames(pg)
        a1 = centre(pg, ".ref[data-id='A'] .halo")
        assert abs(a1[0] - (a0[0] - 80)) <= 1 and abs(a1[1] - (a0[1] + 40)) <= 1, (a0, a1)
        # Two fingers spread apart zoom in about their middle, which stays on its site point.
        mid = box["x"] + 200, box["y"] + 250
        s0 = scale(pg)
        under = site_at(pg, *mid)
        touch("touchStart", (mid[0] - 40, mid[1]), (mid[0] + 40, mid[1]))
        for k in range(1, 11):
            touch("touchMove", (mid[0] - 40 - 8 * k, mid[1]), (mid[0] + 40 + 8 * k, mid[1]))
        touch("touchEnd")
        frames(pg)
        s1 = scale(pg)
        assert s1 / s0 == pytest.approx(240 / 80, rel=0.02)  # the fingers' distance, 80 to 240 px
        after = site_at(pg, *mid)
        assert abs(after[0] - under[0]) * s1 <= 1 and abs(after[1] - under[1]) * s1 <= 1
        shot(pg, "phone-pinched")
    finally:
        context.close()
    assert not console.errors, console.errors


def test_the_page_reconnects_after_a_gateway_restart_and_says_when_data_is_stale(
    tmp_path: Path, browser: Browser
) -> None:
    gw = Gateway(tmp_path)
    context = browser.new_context(viewport={"width": 1280, "height": 720})
    pg = context.new_page()
    console = Console(pg)
    # While the gateway is down the browser itself logs the refused ticket request and the
    # failed socket: expected here, and nothing else is.
    console.allowed += ["ERR_CONNECTION_REFUSED", "WebSocket connection to"]
    conn = "document.querySelector('#conn')"
    try:
        gw.stream("re-1", gw.add_node("re-1"), "loop:N,L,G,H", 4.0).result(30)
        sign_in(pg, gw.base, gw.keys[Role.viewer])
        pg.wait_for_function(f"() => {conn}.className === 'conn live'")
        gw.stop_server()
        pg.wait_for_function(f"() => {conn}.className === 'conn down'")
        text = pg.locator("#conn").inner_text()
        assert text.startswith("offline: ") and "retrying in" in text, text
        assert "connection lost" in text or "gateway unreachable" in text, text
        assert "out of date" in (pg.get_attribute("#conn", "title") or "")
        assert drawn(pg)["re-1"]["stale"]  # everything greyed while the socket is down
        shot(pg, "reconnecting")
        gw.start_server()
        # By itself, with back-off (at most 4 s between attempts) and a fresh ticket.
        pg.wait_for_function(f"() => {conn}.className === 'conn live'", timeout=15000)
        # The new socket carries data: a node's pose and status reach the plan ...
        pose = {
            "type": "pose", "node": "re-1", "site": "paper-room", "t": "2026-12-22T08:00:00Z",
            "revolution": 1, "x_mm": 2500.0, "y_mm": 3500.0, "heading_deg": 30.0,
            "sigma_mm": 20.0, "cov_mm2": [400.0, 0.0, 400.0], "refs_used": ["A", "B", "C"],
            "residual_rms_mm": 6.0, "quality": "ok",
        }  # fmt: skip
        online = {"type": "node_status", "node": "re-1", "site": "paper-room", "state": "online"}
        # The page says "live" when its socket opens, the server subscribes it once the ticket
        # is checked: publish only to a subscriber, and the status and the pose in one batch
        # (two batches would let a frame show the status with the node's stored last pose).
        gw.wait_subscribed()
        gw.publish(online, pose)
        pg.wait_for_function(
            "() => { const d = window.lips.live.drawn()['re-1'];"
            " return d?.stale === false && d.badge === 'ok · 3 refs · 6 mm rms'; }"
        )
        # ... and when it falls silent while online, the page says the data is stale: the
        # node greyed (after 2.5 s) and the connection badge (after 3 s without a message).
        pg.wait_for_function("() => window.lips.live.drawn()['re-1'].badge === 'stale'")
        pg.wait_for_function(f"() => {conn}.className === 'conn stale'", timeout=6000)
        assert "no data for" in pg.locator("#conn").inner_text()
        check_markers(pg, {"re-1": (2500.0, 3500.0)})  # where it was, greyed
        # the list, refreshed once a second, says so too
        pg.wait_for_function(
            "() => document.querySelector(\"#node-list li[data-node='re-1']\")"
            ".classList.contains('stale')"
        )
        state = pg.locator("#node-list li[data-node='re-1'] .badge").first.inner_text()
        assert state == "stale", state
        shot(pg, "stale")
    finally:
        context.close()
        gw.close()
    assert not console.errors, console.errors

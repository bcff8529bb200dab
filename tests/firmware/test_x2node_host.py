"""x2node-host (the firmware core on POSIX, firmware/esp32/host) against the real gateway.

A simulated capture streams through the C++ core and its hand-written WebSocket client to a
gateway on a real socket and poses arrive, from a file and from a simulated X2 writing in
real time to a pty (socat's pair: ``x2node-host --serial`` reads the other end); the
gateway is stopped (1012, after acknowledging what it took) and restarted mid-stream and
the node reconnects and resumes where the new gateway's record says, nothing lost or
stored twice; a link cut mid-stream by a proxy (no close, frames in flight lost) makes the
node resend them, again nothing lost or stored twice; a wrong token is refused and the
node backs off instead of hammering. The binary is built by the firmware step of
scripts/test (cmake); the fixture builds it when missing.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import struct
import subprocess
import sys
from functools import cache
from pathlib import Path

from api._gateway import Running, running_gateway
from api.test_live_path import SCENE, _capture, _offline
from lidar_ips.sim.x2_emulator import Capture
from lidar_ips.site_document import load_site
from lidar_ips.storage import repository as repo
from pty_pair import socat_pty_pair

REPO = Path(__file__).resolve().parents[2]
BUILD = REPO / "build" / "firmware"
BINARY = BUILD / "host" / "x2node-host"


@cache
def _binary() -> Path:
    if not BINARY.exists() or not (BINARY.parent / "x2node-trace").exists():
        subprocess.run(
            ["cmake", "-S", str(REPO / "firmware/esp32/test"), "-B", str(BUILD), "-G", "Ninja"],
            check=True,
            capture_output=True,
        )
        subprocess.run(
            ["cmake", "--build", str(BUILD), "--target", "x2node-host", "x2node-trace"],
            check=True,
            capture_output=True,
        )
    return BINARY


def _write_x2t(cap: Capture, path: Path) -> Path:
    """The capture as a .x2t file (docs/capture-format.md: u64 t_us, u16 n, n bytes)."""
    with path.open("wb") as fh:
        for t_us, payload in cap.records:
            fh.write(struct.pack("<QH", t_us, len(payload)) + payload)
    return path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


async def _node(ws: str, token: str, capture: Path, *extra: str) -> asyncio.subprocess.Process:
    return await asyncio.create_subprocess_exec(
        str(_binary()),
        "--gateway",
        ws,
        "--node",
        "cart-1",
        "--token",
        token,
        "--file",
        str(capture),
        *extra,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )


async def _revolutions(gw: Running) -> list[int]:
    """Revolutions of the stored fixes, after the node's session ended and was flushed."""
    await gw.gateway.nodes.end("cart-1")
    await gw.gateway.writer.flush()
    async with gw.gateway.sessions() as db:
        node = await repo.get_node(db, "cart-1")
        page = await repo.pose_history(db, node.id, limit=1000)
    return [p.revolution for p in page.poses if p.x_mm is not None]


def test_a_capture_streamed_by_x2node_host_gives_the_offline_poses(tmp_path: Path) -> None:
    cap = _capture(seconds=3.0)
    path = _write_x2t(cap, tmp_path / "walk.x2t")

    async def main() -> tuple[int, bytes, list[int], int]:
        async with running_gateway(tmp_path) as gw:
            await gw.add_site(SCENE.site)
            token = await gw.add_node("cart-1", SCENE.site.name)
            proc = await _node(gw.ws, token, path)
            out, _ = await asyncio.wait_for(proc.communicate(), 60)
            lost = gw.gateway.nodes.sessions["cart-1"].link.counters.frames_lost
            return proc.returncode or 0, out, await _revolutions(gw), lost

    code, out, revolutions, lost = asyncio.run(main())
    assert code == 0, out
    assert b"all acknowledged" in out
    assert lost == 0
    assert len(revolutions) == len(set(revolutions))
    assert set(revolutions) == set(_offline(cap))


def test_an_x2_on_a_pty_streamed_by_x2node_host_is_positioned(tmp_path: Path) -> None:
    """``lidar-ips sim --serial`` plays the X2 in real time into one end of a pty pair;
    ``x2node-host --serial`` reads the other end (stamping each read by the clock rule, as
    the ESP32 does) and streams to the gateway, which positions the node."""
    sim = [sys.executable, "-m", "lidar_ips.cli", "sim", "--scene", "paper-room", "--seed",
           "7", "--node", "cart-1", "--path", "static:M"]  # fmt: skip
    site_path = tmp_path / "site.json"
    subprocess.run(
        [*sim, "--seconds", "0.2", "-o", str(tmp_path / "x.x2t"), "--site-out", str(site_path)],
        check=True,
        capture_output=True,
    )
    site = load_site(site_path)

    async def main(a: Path, b: Path) -> tuple[int, bytes, list[int]]:
        async with running_gateway(tmp_path) as gw:
            await gw.add_site(site)
            token = await gw.add_node("cart-1", site.name)
            node = await asyncio.create_subprocess_exec(
                str(_binary()), "--gateway", gw.ws, "--node", "cart-1", "--token", token,
                "--serial", str(b), "--seconds", "6", "--final-ack-timeout", "10",
                stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
            )  # fmt: skip
            x2 = await asyncio.create_subprocess_exec(
                *sim, "--seconds", "5", "--serial", str(a), stderr=asyncio.subprocess.DEVNULL
            )
            await asyncio.wait_for(x2.wait(), 30)
            _, err = await asyncio.wait_for(node.communicate(), 60)
            return node.returncode or 0, err, await _revolutions(gw)

    with socat_pty_pair(tmp_path) as (a, b):
        code, err, revolutions = asyncio.run(main(a, b))
    assert code == 0, err
    # 5 s at 6 Hz, the first ~2 s acquiring: fixes from the live stream, each stored once
    assert len(revolutions) >= 10, (revolutions, err)
    assert len(revolutions) == len(set(revolutions))


def test_a_gateway_restarted_mid_stream_gets_everything_once(tmp_path: Path) -> None:
    cap = _capture(seconds=5.0)
    path = _write_x2t(cap, tmp_path / "walk.x2t")
    port = _free_port()

    async def main() -> tuple[int, bytes, bytes, list[int], int, int]:
        async with running_gateway(tmp_path, port=port) as gw:
            await gw.add_site(SCENE.site)
            token = await gw.add_node("cart-1", SCENE.site.name)
            proc = await _node(gw.ws, token, path, "--realtime", "--final-ack-timeout", "30")
            await asyncio.sleep(2.0)  # the gateway stops mid-stream (1001 GOING_AWAY)
        await asyncio.sleep(0.8)  # the node retries into a closed port meanwhile
        async with running_gateway(tmp_path, port=port) as gw:
            out, err = await asyncio.wait_for(proc.communicate(), 60)
            c = gw.gateway.nodes.sessions["cart-1"].link.counters
            lost, dups = c.frames_lost, c.duplicates
            return proc.returncode or 0, out, err, await _revolutions(gw), lost, dups

    code, out, err, revolutions, lost, dups = asyncio.run(main())
    assert code == 0, (out, err)
    assert b"all acknowledged" in out
    assert err.count(b"connected to") >= 2  # it reconnected
    assert lost == 0
    assert dups == 0  # the restarted gateway asked only for what it lacked
    assert revolutions and len(revolutions) == len(set(revolutions))


def test_a_wrong_token_is_refused_and_the_node_backs_off(tmp_path: Path) -> None:
    cap = _capture(seconds=1.0)
    path = _write_x2t(cap, tmp_path / "walk.x2t")

    async def main() -> tuple[bytes, int]:
        async with running_gateway(tmp_path) as gw:
            await gw.add_site(SCENE.site)
            token = await gw.add_node("cart-1", SCENE.site.name)
            proc = await _node(gw.ws, token[:-4] + "AAAA", path, "--final-ack-timeout", "3")
            _, err = await asyncio.wait_for(proc.communicate(), 30)
            return err, proc.returncode or 0

    err, code = asyncio.run(main())
    assert code == 1  # nothing was acknowledged
    # Refused once (HTTP 403 at the handshake or close 4403), then a 5-minute back-off:
    # no second attempt within the 3 s the node waited.
    assert err.count(b"retrying in 300000 ms") == 1, err
    assert err.count(b"connected to") + err.count(b"cannot connect") == 1, err


class _DroppingProxy:
    """A TCP relay to the gateway that cuts its first connection after ``cut_after``
    node->gateway bytes, both ways at once and without a close (a Wi-Fi drop): what was in
    flight is lost and no ACK for it comes back."""

    def __init__(self, target_port: int, cut_after: int) -> None:
        self.target_port = target_port
        self.cut_after = cut_after
        self.connections = 0
        self.server: asyncio.Server | None = None

    async def start(self) -> int:
        self.server = await asyncio.start_server(self._serve, "127.0.0.1", 0)
        port: int = self.server.sockets[0].getsockname()[1]
        return port

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.connections += 1
        first = self.connections == 1
        up_r, up_w = await asyncio.open_connection("127.0.0.1", self.target_port)

        async def relay(src: asyncio.StreamReader, dst: asyncio.StreamWriter, cut: bool) -> None:
            sent = 0
            while data := await src.read(4096):
                if cut and sent + len(data) > self.cut_after:
                    writer.transport.abort()
                    up_w.transport.abort()
                    return
                sent += len(data)
                dst.write(data)
                await dst.drain()
            dst.close()

        with contextlib.suppress(ConnectionError, OSError):
            await asyncio.gather(relay(reader, up_w, first), relay(up_r, writer, False))


def test_a_link_dropped_mid_stream_is_resent_and_nothing_is_lost_or_stored_twice(
    tmp_path: Path,
) -> None:
    cap = _capture(seconds=4.0)
    path = _write_x2t(cap, tmp_path / "walk.x2t")

    async def main() -> tuple[int, bytes, bytes, list[int], int, int]:
        async with running_gateway(tmp_path) as gw:
            await gw.add_site(SCENE.site)
            token = await gw.add_node("cart-1", SCENE.site.name)
            port = int(gw.ws.rsplit(":", 1)[1])
            proxy = _DroppingProxy(port, cut_after=12_000)
            via = await proxy.start()
            # In real time, so that frames are in flight when the link drops; ACK timeout
            # or the socket's end makes the node reconnect.
            proc = await _node(f"ws://127.0.0.1:{via}", token, path, "--realtime")
            out, err = await asyncio.wait_for(proc.communicate(), 60)
            c = gw.gateway.nodes.sessions["cart-1"].link.counters
            return proc.returncode or 0, out, err, await _revolutions(gw), c.frames_lost, c.gaps

    code, out, err, revolutions, lost, gaps = asyncio.run(main())
    assert code == 0, (out, err)
    resent = int(out.split(b" resent")[0].rsplit(b" ", 1)[1])
    assert resent > 0, out  # frames in flight at the drop went out again
    assert lost == 0 and gaps == 0
    assert len(revolutions) == len(set(revolutions))  # nothing stored twice
    assert set(revolutions) == set(_offline(cap))  # nothing missing

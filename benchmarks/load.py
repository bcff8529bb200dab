"""Load benchmark of the gateway: N simulated nodes at real time over loopback.

    .venv/bin/python benchmarks/load.py [--nodes 10,25,50,100] [--seconds 20] [--warmup 5]
        [--engine positioning|none|both] [--profile N] [--database-url postgresql://...]

Per step (one node count, one engine) it starts a fresh gateway as its own process
(``lidar-ips serve`` on 127.0.0.1, port 0, SQLite in a temporary data folder, or a fresh
database made on the PostgreSQL server of ``--database-url`` and dropped after), registers
the paper-room site, N nodes and a viewer key in its database, and runs the load in one or
two *generator* processes (this script with ``--generate``): every node speaks the ingest
protocol for real (HELLO, WELCOME, ACKs) over its own WebSocket and streams DATA frames at
real time. The generators are cheap: a few walking captures are rendered once, framed once
with :class:`~lidar_ips.ingest.uplink.NodeUplink` (the node's own framing: ~33 frames/s,
~7.8 kB/s, 6 revolutions/s), and each node replays one of them from its own time offset,
with its own sequence numbers and node-clock stamps patched into the header, paced by one
scheduler per process.

A subscriber on ``/api/v1/ws/poses`` (this process) notes when each pose arrives. Figures of
the measured window (after ``--warmup``), per step:

- **sustained**: every node's frames acknowledged, no gap, no engine byte dropped, and at
  least 95 % of the revolutions the nodes completed arrived as poses on the push socket;
- **poses/s** the gateway published (``lidar_ips_poses_total``);
- **p50/p99 gw**: ``lidar_ips_frame_to_push_seconds`` (the gateway's own clock: a job's
  oldest frame handed to the engine to its poses published), interpolated in its buckets;
- **p50/p99 e2e**: from the generator sending the frame that completed a revolution (the
  revolution index is known from the ring starts in the replayed frames) to the subscriber
  receiving its pose; both processes read one machine's clock;
- **lost**: frames not acknowledged at the end, plus the gateway's gap count; **dropped**:
  ``lidar_ips_engine_dropped_bytes`` (an engine queue that overflowed);
- **CPU %** of the gateway process (100 % = one core; its event-loop thread apart) and its
  RSS, from /proc; **us/rev**: gateway CPU per published pose. With ``--engine none`` (the
  gateway's ``engine = none`` benchmark setting: a stand-in that decodes nothing and
  publishes a fixed pose per 1/6 s) that is the gateway's own cost per revolution
  (ingest, hand-off, storage, push), the issue's target being at most 100 us.

``--profile N`` runs one more step of N nodes with the gateway under ``cProfile`` and prints
where its event-loop thread spends its time, by area and by function (cProfile sees that
thread only; the engine threads' share is in the CPU columns).
"""

from __future__ import annotations

import argparse
import asyncio
import bisect
import contextlib
import heapq
import json
import math
import os
import pickle
import pstats
import random
import re
import secrets
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
from sqlalchemy import text
from sqlalchemy.engine import make_url
from sqlalchemy.ext.asyncio import create_async_engine
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed

from lidar_ips.credentials import Role, new_api_key, new_node_token
from lidar_ips.ingest.sim_source import walking_paths
from lidar_ips.ingest.uplink import NodeUplink, UplinkConfig
from lidar_ips.protocol import (
    DEFAULT_FLUSH_AFTER_US,
    MAX_FRAME_BYTES,
    Ack,
    DataFrame,
    Hello,
    MessageType,
    Welcome,
    decode_gateway_message,
    decode_node_message,
    field_offsets,
    ring_start_indices,
)
from lidar_ips.sim.scenes import build_scene
from lidar_ips.sim.trajectories import parse_path
from lidar_ips.sim.x2_emulator import render
from lidar_ips.storage import repository as repo
from lidar_ips.storage.database import create_engine, session_maker
from lidar_ips.storage.migrate import prepare

SCENE = "paper-room"
SCENE_SEED = 7
SCENE_NODE = "cart-1"
CAPTURES = 3
MAX_OFFSET_S = 10.0
"""Nodes start their capture at a random point of its first this many seconds."""
TAIL_S = 1.0
"""Streaming goes on this long after the window, so the window's last poses can arrive."""
BANNER = re.compile(r"gateway on (http://127\.0\.0\.1:\d+)")
_OFF = field_offsets(MessageType.DATA)
_SEQ_AT, _CLOCK_AT = _OFF["seq"], _OFF["node_clock_us"]
_COMPACT_CLOCK_AT = field_offsets(MessageType.DATA_COMPACT)["node_clock_lo"]


def restamp(frame: bytes, seq: int, clock_us: int) -> bytes:
    """``frame`` (DATA or DATA_COMPACT) with its own sequence number and node-clock stamp."""
    buf = bytearray(frame)
    struct.pack_into("<I", buf, _SEQ_AT, seq)  # the same offset in both
    if buf[4] == MessageType.DATA_COMPACT:
        struct.pack_into("<IH", buf, _COMPACT_CLOCK_AT, clock_us & 0xFFFFFFFF, clock_us >> 32)
    else:
        struct.pack_into("<Q", buf, _CLOCK_AT, clock_us)
    return bytes(buf)


_TICK = os.sysconf("SC_CLK_TCK")


# --------------------------------------------------------------------------- captures


@dataclass
class Replay:
    """One capture framed once: per frame its send time and first-sample stamp (us from the
    capture's start), its encoded DATA message, and the packet positions of its ring
    starts."""

    send_us: list[int]
    stamp_us: list[int]
    frames: list[bytes]
    rings: list[tuple[int, ...]]


def make_replays(
    seconds: float, n: int = CAPTURES, flush_after_us: int = DEFAULT_FLUSH_AFTER_US
) -> list[Replay]:
    """``n`` walking captures of ``seconds``, framed as a node frames them (a frame closed
    ``flush_after_us`` after its first packet)."""
    scene = build_scene(SCENE, seed=SCENE_SEED)
    out = []
    for i, path in enumerate(walking_paths(n)):
        traj = parse_path(path, scene.true_site(), node_id=SCENE_NODE)
        cap = render(scene, SCENE_NODE, traj, seconds, seed=100 + i)
        up = NodeUplink(1, UplinkConfig(flush_after_us=flush_after_us))
        up.connect()
        up.on_message(Welcome(1, 0, 2048, 16, 250, 10).encode(), 0)
        timed: list[tuple[int, bytes]] = []
        for t_us, payload in cap.records:
            # the uplink's flush timer, as the node client runs it, between two UART chunks
            while (due := up.flush_due_us()) is not None and due <= t_us:
                timed += [(due, f) for f in up.poll(due)]
            timed += [(t_us, f) for f in up.feed_samples(payload, t_us, t_us)]
            up.on_message(Ack(1, up.next_seq).encode(), t_us)  # keep the ring empty
        r = Replay([], [], [], [])
        for send, f in timed:
            msg = decode_node_message(f, MAX_FRAME_BYTES)
            assert isinstance(msg, DataFrame)
            r.send_us.append(send)
            r.stamp_us.append(msg.node_clock_us)
            r.frames.append(f)
            r.rings.append(tuple(ring_start_indices(msg.payload)))
        out.append(r)
    return out


# --------------------------------------------------------------------------- generator


@dataclass
class _Node:
    name: str
    token: str
    replay: Replay
    first: int  # the capture frame it starts at
    boot_id: int
    start_wall: float = 0.0
    clock0_us: int = 0
    k: int = 0  # the next capture frame
    seq: int = 0
    acked: int = 0
    ws: ClientConnection | None = None
    completes: dict[int, list[int]] = field(default_factory=dict)  # frame -> revolutions
    rev_sent: dict[int, float] = field(default_factory=dict)
    error: str = ""


def _completions(replay: Replay, first: int) -> dict[int, list[int]]:
    """Capture frame -> the revolution indices the gateway's decoder closes on it, for a
    stream that starts at frame ``first``: every ring start closes one, except a ring start
    that is the stream's very first packet (it closes an empty revolution, never counted)."""
    out: dict[int, list[int]] = {}
    rev = 0
    for k in range(first, len(replay.frames)):
        for pos in replay.rings[k]:
            if k == first and pos == 0:
                continue
            out.setdefault(k, []).append(rev)
            rev += 1
    return out


async def _open(node: _Node, ws_base: str) -> None:
    url = f"{ws_base}/api/v1/nodes/{node.name}/stream"
    headers = {"Authorization": f"Bearer {node.token}"}
    ws = await connect(url, additional_headers=headers, compression=None, max_size=MAX_FRAME_BYTES)
    sock = ws.transport.get_extra_info("socket")
    if sock is not None:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    await ws.send(Hello(node.boot_id, 0, 0).encode())
    reply = await ws.recv()
    msg = decode_gateway_message(reply if isinstance(reply, bytes) else reply.encode())
    if not isinstance(msg, Welcome):
        raise RuntimeError(f"node {node.name}: no WELCOME but {msg!r}")
    node.ws = ws


async def _acks(node: _Node) -> None:
    assert node.ws is not None
    with contextlib.suppress(ConnectionClosed):
        async for data in node.ws:
            msg = decode_gateway_message(data if isinstance(data, bytes) else b"")
            if isinstance(msg, Ack):
                node.acked = max(node.acked, msg.next_seq)


async def _generate(spec: dict[str, Any]) -> dict[str, Any]:
    replays: list[Replay] = pickle.loads(Path(spec["replays"]).read_bytes())
    nodes = [
        _Node(n["name"], n["token"], replays[n["capture"]], n["first"], n["boot_id"])
        for n in spec["nodes"]
    ]
    sem = asyncio.Semaphore(32)

    async def open_one(node: _Node) -> None:
        async with sem:
            try:
                await _open(node, spec["ws"])
            except Exception as exc:
                node.error = f"connect: {exc!r}"

    await asyncio.gather(*(open_one(n) for n in nodes))
    readers = [asyncio.create_task(_acks(n)) for n in nodes if n.ws is not None]
    print("READY", flush=True)
    line = await asyncio.to_thread(sys.stdin.readline)
    t0 = float(line.split()[1])
    win0, win1 = t0 + spec["warmup_s"], t0 + spec["warmup_s"] + spec["seconds"]
    end = win1 + TAIL_S
    heap: list[tuple[float, int]] = []
    for i, node in enumerate(nodes):
        if node.ws is None:
            continue
        # Starts spread over one frame period, so the nodes do not send in lock-step.
        node.start_wall = t0 + (i % 97) / 97 * 0.03
        r, node.k = node.replay, node.first
        # A node clock is us since the node's boot: each node booted an hour or so ago.
        uptime_us = 3_600_000_000 + i * 1_000_003
        node.clock0_us = round((node.start_wall - t0) * 1e6) + uptime_us - r.send_us[node.first]
        # The engine and its ``none`` stand-in both close a revolution at each ring start.
        node.completes = _completions(r, node.first)
        heapq.heappush(heap, (node.start_wall, i))
    sent = 0
    while heap:
        due, i = heap[0]
        now = time.time()
        if due > now:
            await asyncio.sleep(due - now)
            continue
        heapq.heappop(heap)
        node = nodes[i]
        r = node.replay
        buf = restamp(r.frames[node.k], node.seq, node.clock0_us + r.stamp_us[node.k])
        assert node.ws is not None
        try:
            await node.ws.send(buf)
        except ConnectionClosed as exc:
            node.error = f"closed: {exc!r}"
            continue
        t_sent = time.time()
        if win0 <= t_sent < win1:
            for rev in node.completes.get(node.k, ()):
                node.rev_sent[rev] = t_sent
        node.seq += 1
        node.k += 1
        sent += 1
        if node.k < len(r.frames):
            nxt = node.start_wall + (r.send_us[node.k] - r.send_us[node.first]) / 1e6
            if nxt < end:
                heapq.heappush(heap, (nxt, i))
    # Every frame acknowledged? (ACKs come at most 250 ms after a frame.)
    deadline = time.time() + 3.0
    while time.time() < deadline and any(n.acked < n.seq for n in nodes if n.ws is not None):
        await asyncio.sleep(0.05)
    for node in nodes:
        if node.ws is not None:
            with contextlib.suppress(Exception):
                await node.ws.close()
    for t in readers:
        t.cancel()
    await asyncio.gather(*readers, return_exceptions=True)
    return {
        "nodes": {
            n.name: {
                "sent": n.seq,
                "acked": n.acked,
                "error": n.error,
                "rev_sent": n.rev_sent,
            }
            for n in nodes
        },
        "frames_sent": sent,
    }


def generator_main(spec_path: str) -> None:
    spec = json.loads(Path(spec_path).read_text())
    result = asyncio.run(_generate(spec))
    Path(spec["result"]).write_text(json.dumps(result))


# --------------------------------------------------------------------------- gateway


def _proc_cpu_s(pid: int, tid: int | None = None) -> float:
    path = f"/proc/{pid}/stat" if tid is None else f"/proc/{pid}/task/{tid}/stat"
    fields = Path(path).read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _TICK  # utime, stime


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return math.nan


@dataclass
class Snapshot:
    wall: float
    cpu_s: float
    loop_cpu_s: float  # the main (event-loop) thread
    metrics: dict[str, float]
    buckets: list[tuple[float, float]]  # (le, cumulative count)


def _parse_metrics(body: str) -> tuple[dict[str, float], list[tuple[float, float]]]:
    values: dict[str, float] = defaultdict(float)
    buckets = []
    for line in body.splitlines():
        if not line or line.startswith("#"):
            continue
        name, _, value = line.rpartition(" ")
        if name.startswith("lidar_ips_frame_to_push_seconds_bucket"):
            le = name.split('le="')[1].split('"')[0]
            buckets.append((math.inf if le == "+Inf" else float(le), float(value)))
        base = name.split("{")[0]
        values[base] += float(value)
        if base == "lidar_ips_poses_total":
            values[name] = float(value)  # per quality too
    return dict(values), buckets


async def _snapshot(http: httpx.AsyncClient, base: str, pid: int) -> Snapshot:
    body = (await http.get(f"{base}/metrics")).text
    values, buckets = _parse_metrics(body)
    return Snapshot(time.time(), _proc_cpu_s(pid), _proc_cpu_s(pid, pid), values, buckets)


def quantile(buckets: list[tuple[float, float]], q: float) -> float:
    """``histogram_quantile`` of Prometheus: linear within the bucket the rank falls in."""
    if not buckets or buckets[-1][1] <= 0:
        return math.nan
    rank = q * buckets[-1][1]
    lo_le, lo_n = 0.0, 0.0
    for le, n in buckets:
        if n >= rank:
            if math.isinf(le):
                return lo_le
            return lo_le + (le - lo_le) * (rank - lo_n) / max(n - lo_n, 1e-12)
        lo_le, lo_n = le, n
    return math.nan


def _pct(values: list[float], q: float) -> float:
    if not values:
        return math.nan
    s = sorted(values)
    return s[min(len(s) - 1, round(q * (len(s) - 1)))]


def demo_calibration() -> dict[str, Any]:
    """The calibration ``lidar-ips demo`` makes for the simulated room (kept in the temporary
    folder after the first run): the nodes run calibrated, as in the demo."""
    from lidar_ips.cli.serve_cmd import _demo_calibration

    folder = Path(tempfile.gettempdir()) / "lidar-ips-load-calibration"
    folder.mkdir(exist_ok=True)
    return _demo_calibration(folder, build_scene(SCENE, seed=SCENE_SEED).site)


async def _prepare_db(
    url: str, n: int, calibration: dict[str, Any] | None
) -> tuple[list[tuple[str, str]], str]:
    scene = build_scene(SCENE, seed=SCENE_SEED)
    site = scene.site
    engine = create_engine(url)
    try:
        await prepare(engine)
        async with session_maker(engine)() as db:
            row, _ = await repo.import_site(db, site, author="load")
            if calibration is not None:
                cal = await repo.add_calibration(db, row.id, calibration, label="load")
                await repo.apply_calibration(db, row.id, cal.id, author="load")
            nodes = []
            heading = site.nodes[0].heading_deg if site.nodes else None
            for i in range(n):
                name, tok = f"load-{i + 1}", new_node_token()
                await repo.register_node(db, name, tok.digest, site_id=row.id, heading_deg=heading)
                nodes.append((name, tok.secret))
            key = new_api_key()
            await repo.create_api_key(
                db, name="load", prefix=key.key_id, key_hash=key.digest, role=Role.viewer.name
            )
            await db.commit()
    finally:
        await engine.dispose()
    return nodes, key.secret


async def _pg(admin: str, statement: str) -> None:
    engine = create_async_engine(
        make_url(admin).set(drivername="postgresql+asyncpg"), isolation_level="AUTOCOMMIT"
    )
    try:
        async with engine.connect() as conn:
            await conn.execute(text(statement))
    finally:
        await engine.dispose()


def _start_gateway(
    data_dir: Path, url: str, engine: str, profile: Path | None
) -> tuple[subprocess.Popen[str], str]:
    env = {
        **os.environ,
        "LIDAR_IPS_DATA_DIR": str(data_dir),
        "LIDAR_IPS_DATABASE_URL": url,
        "LIDAR_IPS_ENGINE": engine,
        "LIDAR_IPS_LOG_LEVEL": "warning",
        "LIDAR_IPS_LIMITS__CONNECTION_ATTEMPTS_PER_MINUTE": "1000",
    }
    serve = ["-m", "lidar_ips.cli", "serve", "--port", "0"]
    if profile is not None:  # this script, profiling only between SIGUSR1 and SIGUSR2
        serve = [__file__, "--serve-profiled", str(profile)]
    proc = subprocess.Popen(
        [sys.executable, *serve],
        env=env,
        stdout=subprocess.PIPE,
        stderr=open(data_dir / "gateway.log", "w"),  # noqa: SIM115 (the child owns it)
        text=True,
    )
    assert proc.stdout is not None
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        m = BANNER.search(line)
        if m:
            # serve prints a line per node every 10 s: keep reading, or it blocks on a full pipe
            threading.Thread(target=proc.stdout.read, daemon=True).start()
            return proc, m.group(1)
    proc.kill()
    raise RuntimeError("the gateway did not start: " + (data_dir / "gateway.log").read_text())


# --------------------------------------------------------------------------- a step


@dataclass
class Step:
    nodes: int
    engine: str
    connected: int = 0
    sustained: bool = False
    poses_s: float = 0.0
    revs_s: float = 0.0  # revolutions the nodes completed in the window, per s
    delivered: float = 0.0  # share of them that arrived as poses
    ok_share: float = 0.0  # share of the published poses of quality ok
    p50_gw_ms: float = math.nan
    p99_gw_ms: float = math.nan
    p50_e2e_ms: float = math.nan
    p99_e2e_ms: float = math.nan
    frames_s: float = 0.0
    unacked: int = 0
    gaps: float = 0.0
    dropped_bytes: float = 0.0
    cpu_pct: float = 0.0
    loop_pct: float = 0.0
    gen_cpu_pct: float = 0.0
    rss_mb: float = 0.0
    us_per_rev: float = math.nan
    load_avg: str = ""
    errors: list[str] = field(default_factory=list)


async def _subscribe(ws_base: str, key: str, into: list[tuple[str, int, float]]) -> None:
    headers = {"Authorization": f"Bearer {key}"}
    async with connect(f"{ws_base}/api/v1/ws/poses", additional_headers=headers) as ws:
        with contextlib.suppress(ConnectionClosed):
            async for msg in ws:
                t = time.time()
                data = json.loads(msg)
                for m in data if isinstance(data, list) else [data]:
                    if m.get("type") == "pose":
                        into.append((m["node"], int(m["revolution"]), t))


async def run_step(
    n: int,
    engine: str,
    args: argparse.Namespace,
    *,
    replays_path: Path,
    replays: list[Replay],
    calibration: dict[str, Any] | None,
    profile: Path | None = None,
) -> Step:
    step = Step(n, engine, load_avg=" ".join(Path("/proc/loadavg").read_text().split()[:3]))
    tmp = Path(tempfile.mkdtemp(prefix="lidar-ips-load-"))
    pg_name = None
    if args.database_url:
        pg_name = f"lidar_ips_load_{secrets.token_hex(4)}"
        await _pg(args.database_url, f'CREATE DATABASE "{pg_name}"')
        url = make_url(args.database_url).set(database=pg_name).render_as_string(False)
    else:
        url = f"sqlite:///{tmp / 'lidar-ips.db'}"
    try:
        tokens, key = await _prepare_db(url, n, calibration)
        gw, base = _start_gateway(tmp, url, engine, profile)
        try:
            await _drive(
                step,
                gw,
                base,
                tokens=tokens,
                key=key,
                args=args,
                replays_path=replays_path,
                replays=replays,
                tmp=tmp,
                profiled=profile is not None,
            )
        except Exception as exc:  # an overloaded gateway: report the step, run the next
            step.sustained = False
            step.errors.insert(0, f"step failed: {exc!r}")
        finally:
            gw.send_signal(signal.SIGTERM)
            try:
                gw.wait(60)
            except subprocess.TimeoutExpired:
                gw.kill()
    finally:
        if pg_name is not None:
            await _pg(args.database_url, f'DROP DATABASE IF EXISTS "{pg_name}" WITH (FORCE)')
        log = tmp / "gateway.log"
        errors = (
            [ln for ln in log.read_text().splitlines() if "ERROR" in ln] if log.exists() else []
        )
        step.errors += [f"gateway: {ln}" for ln in errors]
        shutil.rmtree(tmp, ignore_errors=True)
    return step


async def _drive(
    step: Step,
    gw: subprocess.Popen[str],
    base: str,
    *,
    tokens: list[tuple[str, str]],
    key: str,
    args: argparse.Namespace,
    replays_path: Path,
    replays: list[Replay],
    tmp: Path,
    profiled: bool,
) -> None:
    ws_base = "ws" + base[4:]
    rng = random.Random(len(tokens))
    gens = args.generators or (1 if len(tokens) <= 50 else 2)
    specs: list[list[dict[str, Any]]] = [[] for _ in range(gens)]
    for i, (name, tok) in enumerate(tokens):
        offset_us = rng.uniform(0, MAX_OFFSET_S * 1e6)
        first = bisect.bisect_left(replays[i % len(replays)].send_us, offset_us)
        specs[i % gens].append(
            {
                "name": name,
                "token": tok,
                "capture": i % len(replays),
                "first": first,
                "boot_id": rng.randrange(1, 2**32),
            }
        )
    received: list[tuple[str, int, float]] = []
    sub = asyncio.create_task(_subscribe(ws_base, key, received))
    procs = []
    results = []
    for g, nodes in enumerate(specs):
        spec_path, result = tmp / f"gen{g}.json", tmp / f"gen{g}.result.json"
        spec = {
            "ws": ws_base,
            "nodes": nodes,
            "replays": str(replays_path),
            "engine": step.engine,
            "warmup_s": args.warmup,
            "seconds": args.seconds,
            "result": str(result),
        }
        spec_path.write_text(json.dumps(spec))
        procs.append(
            subprocess.Popen(
                [sys.executable, __file__, "--generate", str(spec_path)],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                text=True,
            )
        )
        results.append(result)
    try:
        a, b, c, gen_cpu_s = await _window(step, gw, base, procs, args=args, profiled=profiled)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        sub.cancel()
        await asyncio.gather(sub, return_exceptions=True)
    _figures(step, (a, b, c), gen_cpu_s, results=results, received=received, args=args)


async def _window(
    step: Step,
    gw: subprocess.Popen[str],
    base: str,
    procs: list[subprocess.Popen[str]],
    *,
    args: argparse.Namespace,
    profiled: bool,
) -> tuple[Snapshot, Snapshot, Snapshot, float]:
    """Start the generators together, snapshot the gateway at the window's start and end
    and after the generators finished; the generators' CPU seconds in the window."""
    for p in procs:
        assert p.stdout is not None
        line = await asyncio.to_thread(p.stdout.readline)
        if not line.startswith("READY"):
            raise RuntimeError(f"a generator failed: {line!r}")
    t0 = time.time() + 0.5
    for p in procs:
        assert p.stdin is not None
        p.stdin.write(f"GO {t0}\n")
        p.stdin.flush()
    # An overloaded gateway answers /metrics late; a minute is still an answer.
    async with httpx.AsyncClient(timeout=60) as http:
        await asyncio.sleep(max(0.0, t0 + args.warmup - time.time()))
        a = await _snapshot(http, base, gw.pid)
        gen_a = sum(_proc_cpu_s(p.pid) for p in procs)
        if profiled:
            gw.send_signal(signal.SIGUSR1)
        await asyncio.sleep(max(0.0, t0 + args.warmup + args.seconds - time.time()))
        if profiled:
            gw.send_signal(signal.SIGUSR2)
        b = await _snapshot(http, base, gw.pid)
        gen_b = sum(_proc_cpu_s(p.pid) for p in procs)
        step.rss_mb = _rss_mb(gw.pid)
        for p in procs:
            await asyncio.to_thread(p.wait)
        await asyncio.sleep(0.5)
        c = await _snapshot(http, base, gw.pid)  # after the tail: every frame counted
    return a, b, c, gen_b - gen_a


def _figures(
    step: Step,
    snaps: tuple[Snapshot, Snapshot, Snapshot],
    gen_cpu_s: float,
    *,
    results: list[Path],
    received: list[tuple[str, int, float]],
    args: argparse.Namespace,
) -> None:
    """The step's figures from the snapshots at the window's start and end and after the
    tail (``a``, ``b``, ``c``), the generators' results and the poses received."""
    a, b, c = snaps
    dt = b.wall - a.wall

    def delta(name: str, x: Snapshot = a, y: Snapshot = b) -> float:
        return y.metrics.get(name, 0.0) - x.metrics.get(name, 0.0)

    poses = delta("lidar_ips_poses_total")
    step.ok_share = delta('lidar_ips_poses_total{quality="ok"}') / poses if poses else 0.0
    step.poses_s = poses / dt
    step.frames_s = delta("lidar_ips_frames_total") / dt
    step.cpu_pct = 100 * (b.cpu_s - a.cpu_s) / dt
    step.loop_pct = 100 * (b.loop_cpu_s - a.loop_cpu_s) / dt
    step.gen_cpu_pct = 100 * gen_cpu_s / dt
    step.us_per_rev = 1e6 * (b.cpu_s - a.cpu_s) / poses if poses else math.nan
    hist = [(le, nb - na) for (le, nb), (_, na) in zip(b.buckets, a.buckets, strict=True)]
    step.p50_gw_ms = 1e3 * quantile(hist, 0.50)
    step.p99_gw_ms = 1e3 * quantile(hist, 0.99)
    step.gaps = delta("lidar_ips_lost_frames_total", a, c)
    step.dropped_bytes = delta("lidar_ips_engine_dropped_bytes_total", a, c)
    arrived = {(node, rev): t for node, rev, t in received}
    latencies, expected = [], 0
    for path in results:
        res = json.loads(path.read_text())
        for name, node in res["nodes"].items():
            if node["error"]:
                step.errors.append(f"{name}: {node['error']}")
                continue
            step.connected += 1
            step.unacked += node["sent"] - node["acked"]
            for rev, sent in node["rev_sent"].items():
                expected += 1
                got = arrived.get((name, int(rev)))
                if got is not None:
                    latencies.append(got - sent)
    step.revs_s = expected / args.seconds
    step.delivered = len(latencies) / expected if expected else 0.0
    step.p50_e2e_ms = 1e3 * _pct(latencies, 0.50)
    step.p99_e2e_ms = 1e3 * _pct(latencies, 0.99)
    step.sustained = (
        step.connected == step.nodes
        and step.unacked == 0
        and step.gaps == 0
        and step.dropped_bytes == 0
        and step.delivered >= 0.95
    )


# --------------------------------------------------------------------------- report

_HEAD = (
    f"{'nodes':>5} {'engine':>11} {'sust':>4} {'frames/s':>8} {'poses/s':>7} {'ok':>4} "
    f"{'deliv':>5} {'p50gw':>6} {'p99gw':>6} {'p50e2e':>6} {'p99e2e':>6} {'lost':>4} {'dropB':>7} "
    f"{'cpu%':>5} {'loop%':>5} {'gen%':>5} {'rssMB':>6} {'us/rev':>6}  load"
)


def _row(s: Step) -> str:
    return (
        f"{s.nodes:>5} {s.engine:>11} {'yes' if s.sustained else 'NO':>4} {s.frames_s:>8.0f} "
        f"{s.poses_s:>7.0f} {100 * s.ok_share:>3.0f}% {100 * s.delivered:>4.0f}% "
        f"{s.p50_gw_ms:>6.1f} {s.p99_gw_ms:>6.1f} "
        f"{s.p50_e2e_ms:>6.1f} {s.p99_e2e_ms:>6.1f} {s.unacked + int(s.gaps):>4} "
        f"{s.dropped_bytes:>7.0f} {s.cpu_pct:>5.0f} {s.loop_pct:>5.0f} {s.gen_cpu_pct:>5.0f} "
        f"{s.rss_mb:>6.0f} {s.us_per_rev:>6.0f}  {s.load_avg}"
    )


_AREAS = (
    ("node link + protocol", ("lidar_ips/ingest/link.py", "lidar_ips/protocol.py",
                              "lidar_ips/ingest/clock.py")),
    ("node socket handler", ("lidar_ips/api/routes/node_stream.py",)),
    ("sessions + engine hand-off", ("lidar_ips/ingest/sessions.py",
                                    "lidar_ips/ingest/engine_pool.py", "concurrent/futures")),
    ("push", ("lidar_ips/push.py", "lidar_ips/api/routes/push.py", "json/")),
    ("storage", ("lidar_ips/storage/", "sqlalchemy/", "aiosqlite/", "asyncpg/", "sqlite3/")),
    ("metrics", ("prometheus_client/",)),
    ("engine (on the loop)", ("lidar_ips/core/", "numpy/")),
    ("websocket + ASGI", ("uvicorn/", "websockets/", "starlette/", "fastapi/")),
    ("asyncio + selectors", ("asyncio/", "selectors.py", "threading.py")),
)  # fmt: skip


def _area(filename: str, func: str) -> str:
    for name, parts in _AREAS:
        if any(p in filename for p in parts):
            return name
    if filename == "~":
        if "socket" in func or "select" in func or "epoll" in func:
            return "asyncio + selectors"
        return "builtins (C)"
    return "other"


def print_profile(path: Path, seconds: float, top: int = 25) -> None:
    st = pstats.Stats(str(path))
    raw: dict[tuple[str, int, str], tuple[int, int, float, float, Any]] = st.stats  # type: ignore[attr-defined]
    total = sum(v[2] for v in raw.values())
    by_area: dict[str, float] = defaultdict(float)
    for (filename, _, func), v in raw.items():
        by_area[_area(filename, func)] += v[2]
    idle = sum(v[2] for (_, _, fn), v in raw.items() if "epoll" in fn)
    print(f"\nevent-loop thread under cProfile: {total:.1f} s of profiled time "
          f"({idle:.1f} s of it waiting in epoll)")  # fmt: skip
    print(f"{'area':<28} {'self s':>7} {'share':>6}  (waiting excluded)")
    busy = max(total - idle, 1e-9)
    by_area["asyncio + selectors"] -= idle
    for name, tt in sorted(by_area.items(), key=lambda kv: -kv[1]):
        print(f"{name:<28} {tt:>7.2f} {100 * tt / busy:>5.0f}%")
    print(f"\ntop {top} functions by self time:")
    rows = sorted(raw.items(), key=lambda kv: -kv[1][2])[:top]
    for (filename, line, func), (_, nc, tt, ct, _) in rows:
        where = filename.split("site-packages/")[-1].split("server/")[-1]
        print(f"{tt:>7.2f} s {ct:>7.2f} s cum {nc:>9} calls  {func} ({where}:{line})")


# --------------------------------------------------------------------------- main


def _nodes(text_: str) -> list[int]:
    return [int(x) for x in text_.split(",") if x.strip()]


def serve_profiled(out: str) -> None:
    """``lidar-ips serve --port 0`` with cProfile on its main (event-loop) thread from
    SIGUSR1 to SIGUSR2 (the measured window), the statistics written to ``out``."""
    import cProfile

    from lidar_ips.cli import main as cli_main

    prof = cProfile.Profile()

    def start(sig: int, frame: object) -> None:
        prof.enable()

    def stop(sig: int, frame: object) -> None:
        prof.disable()
        prof.dump_stats(out)

    signal.signal(signal.SIGUSR1, start)
    signal.signal(signal.SIGUSR2, stop)
    sys.exit(cli_main(["serve", "--port", "0"]))


def main() -> None:
    if len(sys.argv) == 3 and sys.argv[1] == "--generate":
        generator_main(sys.argv[2])
        return
    if len(sys.argv) == 3 and sys.argv[1] == "--serve-profiled":
        serve_profiled(sys.argv[2])
        return
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--nodes", type=_nodes, default=[10, 25, 50, 100], help="node counts")
    p.add_argument("--seconds", type=float, default=20.0, help="measured seconds per step")
    p.add_argument("--warmup", type=float, default=5.0, help="seconds before the window")
    p.add_argument("--engine", choices=("positioning", "none", "both"), default="both")
    p.add_argument(
        "--flush-ms",
        type=float,
        default=DEFAULT_FLUSH_AFTER_US / 1000,
        help="the nodes' frame flush delay, ms (default: the protocol's)",
    )
    p.add_argument("--generators", type=int, default=0, help="load processes (0: 1 or 2)")
    p.add_argument("--profile", type=int, default=0, metavar="N",
                   help="one more step of N nodes under cProfile (0: none)")  # fmt: skip
    p.add_argument("--profile-engine", choices=("positioning", "none"), default="positioning")
    p.add_argument(
        "--database-url",
        default=None,
        help="a PostgreSQL server URL: each step gets a fresh database on it",
    )
    args = p.parse_args()
    engines = ["positioning", "none"] if args.engine == "both" else [args.engine]
    span = args.warmup + args.seconds + TAIL_S + MAX_OFFSET_S + 2.0
    t = time.perf_counter()
    replays = make_replays(span, flush_after_us=round(args.flush_ms * 1000))
    r0 = replays[0]
    print(
        f"{CAPTURES} captures of {span:.0f} s rendered and framed in "
        f"{time.perf_counter() - t:.1f} s: {len(r0.frames) / span:.1f} frames/s, "
        f"{sum(map(len, r0.frames)) / span / 1000:.1f} kB/s, "
        f"{sum(map(len, r0.rings)) / span:.2f} revolutions/s per node "
        f"(frames flushed {args.flush_ms:g} ms after their first packet)"
    )
    print(f"machine: {os.cpu_count()} cores, load average {Path('/proc/loadavg').read_text()[:14]}"
          f"; database {'PostgreSQL' if args.database_url else 'SQLite'}; "
          f"{args.warmup:g} s warm-up + {args.seconds:g} s measured per step")  # fmt: skip
    cal = demo_calibration()
    with tempfile.TemporaryDirectory(prefix="lidar-ips-load-") as tmp:
        rp = Path(tmp) / "replays.pickle"
        rp.write_bytes(pickle.dumps(replays))
        print(_HEAD, flush=True)
        for engine in engines:
            for n in args.nodes:
                step = asyncio.run(
                    run_step(n, engine, args, replays_path=rp, replays=replays, calibration=cal)
                )
                print(_row(step), flush=True)
                for e in step.errors[:3]:
                    print(f"      {e}")
        if args.profile:
            prof = Path(tmp) / "gateway.prof"
            step = asyncio.run(
                run_step(
                    args.profile,
                    args.profile_engine,
                    args,
                    replays_path=rp,
                    replays=replays,
                    calibration=cal,
                    profile=prof,
                )
            )
            print(_row(step) + "   (under cProfile)", flush=True)
            print_profile(prof, args.seconds)


if __name__ == "__main__":
    main()

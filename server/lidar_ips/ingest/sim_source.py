"""A simulated node as a node source: an emulated X2 walking a path in a scene, in real time.

``lidar-ips demo`` and ``serve --simulate N`` attach simulated nodes through the same
network protocol and client a real host node uses (``lidar_ips.ingest.node_client``); this
module makes their bytes. The emulator (``lidar_ips.sim.x2_emulator``) renders one block of
3000 samples (1 s) at a time, ~50 ms of CPU on this machine, in a worker thread so the event
loop keeps its timing; the next block is rendered while the current one is paced out.

Stamps: the emulator's record times (acquisition of each record's first sample, from 0 s)
rebased onto the node clock of this process at the start (``base_us``), so in real time the
stamps match the wall clock the gateway fits them against.
"""

from __future__ import annotations

import asyncio
import time
import zlib
from collections.abc import AsyncGenerator, Iterator

import numpy as np

from lidar_ips.errors import SceneError
from lidar_ips.ingest.node_sources import NodeChunk, NodeSource, Stamping, _pace, node_clock_us
from lidar_ips.sim.scene import Scene
from lidar_ips.sim.scenes import build_scene
from lidar_ips.sim.scenes.paper_room import TEST_POINTS
from lidar_ips.sim.trajectories import DEFAULT_SPEED_MM_S, parse_path
from lidar_ips.sim.x2_emulator import Block, X2Config, X2Emulator

#: loops over the paper room's test points (Table 2), each a different walk; walking_paths
#: starts with these and then draws more
PAPER_ROOM_WALKS: tuple[str, ...] = (
    "loop:N,L,G,H",
    "loop:K,J,I,M",
    "loop:D,G,L,N,H",
    "loop:J,I,L,M",
    "loop:H,D,J,K",
    "loop:G,I,M,D",
)
_SPEEDS_MM_S = (1400.0, 1100.0, 1700.0, 900.0)


def walking_paths(n: int, seed: int = 0) -> list[str]:
    """``n`` distinct walking paths (``--path`` syntax) in the ``paper-room`` scene.

    The first are :data:`PAPER_ROOM_WALKS`; more are loops through 3 to 5 distinct test
    points drawn with ``seed``, at one of four walking speeds (900-1700 mm/s), so any number
    of simulated nodes walk different paths. Deterministic for a given (n, seed).
    """
    if n < 0:
        raise SceneError(f"number of paths must be >= 0, got {n}")
    paths = list(PAPER_ROOM_WALKS[:n])
    seen = set(paths)
    rng = np.random.default_rng(seed)
    ids = sorted(TEST_POINTS)
    while len(paths) < n:
        k = int(rng.integers(3, 6))
        pts = [ids[i] for i in rng.choice(len(ids), size=k, replace=False)]
        speed = _SPEEDS_MM_S[int(rng.integers(len(_SPEEDS_MM_S)))]
        path = f"loop:{','.join(pts)};speed={speed:g}"
        if path not in seen:
            seen.add(path)
            paths.append(path)
    return paths


def run_seed_for(seed: int, node_id: str) -> int:
    """The capture seed of one node (motor phase, noise): distinct per node id, stable."""
    return (seed * 0x9E3779B1 + zlib.crc32(node_id.encode())) & 0x7FFFFFFF


def simulated_node_chunks(
    scene_name: str | Scene,
    node_id: str,
    path: str,
    seed: int = 0,
    *,
    seconds: float | None = None,
    realtime: bool = True,
    run_seed: int | None = None,
    scene_node: str | None = None,
    speed_mm_s: float = DEFAULT_SPEED_MM_S,
    config: X2Config | None = None,
    base_us: int | None = None,
) -> NodeSource:
    """A simulated node ``node_id`` walking ``path`` in a scene, forever or ``seconds`` long.

    ``scene_name``: a built-in scene name (``paper-room``, ``NAME:VARIANT``) or a built
    ``Scene``; ``seed``: the installation (the same for all nodes of one room); ``run_seed``:
    the capture (default: :func:`run_seed_for`, distinct per node id). The X2 sits on the
    scene's node ``scene_node`` (its heading and range scale; default ``node_id`` when the
    scene has it, else the scene's first node, so any number of nodes share one template).
    ``realtime``: each record leaves when the wall clock reaches its stamp (live);
    otherwise as fast as it is consumed. ``SceneError`` for a bad scene, node or path.
    """
    scene = build_scene(scene_name, seed=seed) if isinstance(scene_name, str) else scene_name
    ids = [n.id for n in scene.site.nodes]
    if scene_node is None:
        if not ids:
            raise SceneError(f"scene {scene.name!r} has no node to put the X2 on")
        scene_node = node_id if node_id in ids else ids[0]
    scene.node(scene_node)
    if seconds is not None and not seconds > 0:
        raise SceneError(f"seconds must be > 0 (or None: forever), got {seconds}")
    trajectory = parse_path(path, scene.true_site(), node_id=scene_node, speed_mm_s=speed_mm_s)
    emulator = X2Emulator(
        scene,
        scene_node,
        trajectory,
        run_seed_for(seed, node_id) if run_seed is None else run_seed,
        config or X2Config(),
    )
    chunks = _emulated(emulator.blocks(seconds), realtime, base_us)
    return NodeSource(chunks, Stamping.SAMPLES, realtime, f"sim {node_id} ({path})")


async def _emulated(
    blocks: Iterator[Block], realtime: bool, base_us: int | None
) -> AsyncGenerator[NodeChunk, None]:
    start_ns = time.monotonic_ns()
    base = node_clock_us() if base_us is None else base_us
    nxt = asyncio.ensure_future(asyncio.to_thread(next, blocks, None))
    try:
        while True:
            block = await nxt
            if block is None:
                return
            nxt = asyncio.ensure_future(asyncio.to_thread(next, blocks, None))
            for t_us, payload in block.records:
                if realtime:
                    await _pace(start_ns, t_us)
                yield base + t_us, payload
    finally:
        # A thread cannot be cancelled: wait for the block it renders (<= ~50 ms) so no
        # worker outlives the source.
        await asyncio.gather(nxt, return_exceptions=True)

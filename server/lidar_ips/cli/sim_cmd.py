"""``lidar-ips sim``: a simulated X2 node in a scene, written as a capture or to a serial port.

Examples::

    lidar-ips sim --scene paper-room --node cart-1 --path static:M --seconds 10 -o m.x2t
    lidar-ips sim --path "line:N,L" --speed 1400 --gait -o walk.x2t --truth walk.csv
    lidar-ips sim --variant flush+e-left --seed 4 --site-out site.json -o - > s.x2t
    lidar-ips sim --path static:M --raw -o m.bin
    lidar-ips sim --path "loop:N,L,G,H" --seconds 0 --serial /dev/pts/5   # until Ctrl-C

Output: ``.x2t`` timed records (``lidar_ips.core.capture``) or, with ``--raw``, the bare
byte stream. ``--serial`` sends the raw bytes to a port at 115200 baud, paced in real time
by the records' timestamps, so the gateway sees what it would see from a real X2.
``--truth`` writes the true pose at ``--truth-rate`` Hz; ``--site-out`` the scene's
*surveyed* site document (what an operator would enter), not the truth.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import math
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, BinaryIO, Protocol

import numpy as np

from lidar_ips.core.capture import encode_record
from lidar_ips.core.site import Site
from lidar_ips.core.x2 import BAUD_RATE
from lidar_ips.errors import CaptureError, SceneError, SourceError
from lidar_ips.sim.error_model import ErrorModel
from lidar_ips.sim.scenes import build_scene, scene_names
from lidar_ips.sim.trajectories import DEFAULT_SPEED_MM_S, Trajectory, parse_path
from lidar_ips.sim.x2_emulator import X2Config, X2Emulator
from lidar_ips.site_document import site_to_document

logger = logging.getLogger(__name__)


class _Writable(Protocol):
    def write(self, data: bytes, /) -> int | None: ...
    def flush(self) -> None: ...


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = subparsers.add_parser(
        "sim",
        help="simulate an X2 node in a scene (capture file or serial port)",
        description=__doc__.split("\n\n")[0] if __doc__ else None,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Path syntax: static[:ID|:X,Y] | line:P,Q[,...] | loop:P,Q,...  | "
        "turn[:ID|:X,Y], options after ';' (speed=, accel=, dwell=, wait=, heading=, "
        "rate=, gait). See docs/simulator.md.",
    )
    scene = p.add_argument_group("scene")
    scene.add_argument(
        "--scene",
        default="paper-room",
        help=f"built-in scene, optionally NAME:VARIANT ({', '.join(scene_names())})",
    )
    scene.add_argument(
        "--variant",
        default=None,
        help="scene variant, modifiers joined by '+' (paper-room: nominal, flush, poles, "
        "e-left, e-bottom, pessimistic, ideal)",
    )
    scene.add_argument(
        "--seed", type=int, default=0, help="installation seed: survey errors, biases (0)"
    )
    scene.add_argument(
        "--run-seed",
        type=int,
        default=None,
        help="capture seed: noise, motor phase, jitter, garbage (default: --seed)",
    )
    scene.add_argument(
        "--noise",
        choices=("nominal", "pessimistic", "ideal"),
        default=None,
        help="error model preset (default: the variant's, nominal)",
    )
    motion = p.add_argument_group("node and motion")
    motion.add_argument("--node", default=None, help="node id (default: the site's first)")
    motion.add_argument("--path", default="static", help="trajectory (default: static)")
    motion.add_argument(
        "--speed",
        type=float,
        default=DEFAULT_SPEED_MM_S,
        help=f"walking speed, mm/s ({DEFAULT_SPEED_MM_S:g})",
    )
    motion.add_argument("--gait", action="store_true", help="add the walking gait")
    motion.add_argument(
        "--seconds",
        type=float,
        default=10.0,
        help="capture length in s (10); 0 streams until interrupted (--serial only)",
    )
    x2 = p.add_argument_group("X2 and node")
    x2.add_argument("--motor-hz", type=float, default=6.0, help="revolution rate (6)")
    x2.add_argument(
        "--no-ct-freq",
        action="store_true",
        help="leave CT bits 7..1 of ring-start packets zero (no frequency)",
    )
    x2.add_argument(
        "--garbage",
        type=float,
        default=0.0,
        metavar="RATE",
        help="probability per packet of 1..16 garbage bytes after it (0)",
    )
    x2.add_argument(
        "--power-on",
        action="store_true",
        help="start with the power-on device-info and A5 5A 05 00 00 40 81 frames",
    )
    out = p.add_argument_group("output")
    out.add_argument("-o", "--output", default=None, help="capture file, '-' for stdout")
    out.add_argument("--raw", action="store_true", help="write a raw .bin stream, no records")
    out.add_argument(
        "--serial", default=None, metavar="PORT", help="stream in real time to a serial port"
    )
    out.add_argument("--truth", default=None, metavar="CSV", help="write the true pose track")
    out.add_argument("--truth-rate", type=float, default=100.0, help="truth CSV rate, Hz (100)")
    out.add_argument(
        "--site-out", default=None, metavar="JSON", help="write the surveyed site document"
    )
    p.set_defaults(func=run)


# --------------------------------------------------------------------------- documents


def site_document(site: Site) -> dict[str, Any]:
    """The site as the JSON mapping of a site document (``docs/site.schema.json``),
    validated on the way out (``lidar_ips.site_document.site_to_document``)."""
    return site_to_document(site)


def write_truth_csv(path: Path, trajectory: Trajectory, seconds: float, rate_hz: float) -> int:
    """The true pose at ``rate_hz`` over [0, seconds): rows ``t_s,x_mm,y_mm,heading_deg``."""
    if not rate_hz > 0:
        raise SceneError(f"--truth-rate must be > 0 Hz, got {rate_hz}")
    t = np.arange(0.0, seconds, 1.0 / rate_hz)
    x, y, h = trajectory.pose(t)
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t_s", "x_mm", "y_mm", "heading_deg"])
        for row in zip(t, x, y, h, strict=True):
            w.writerow([f"{row[0]:.4f}", f"{row[1]:.3f}", f"{row[2]:.3f}", f"{row[3]:.4f}"])
    return int(t.size)


# --------------------------------------------------------------------------- streaming


def stream_paced(
    port: _Writable,
    records: Iterable[tuple[int, bytes]],
    *,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> tuple[int, int]:
    """Write each record's payload when the wall clock reaches its ``t_us``.

    Returns (records, bytes) written. A writer that falls behind does not sleep; it
    catches up as fast as the port takes the bytes.
    """
    start = clock()
    n_rec = n_bytes = 0
    for t_us, payload in records:
        delay = start + t_us / 1e6 - clock()
        if delay > 0:
            sleep(delay)
        port.write(payload)
        port.flush()
        n_rec += 1
        n_bytes += len(payload)
    return n_rec, n_bytes


def _open_serial(port: str) -> Any:
    import serial  # pyserial: shell only, never in core/ or sim/

    try:
        return serial.Serial(port, BAUD_RATE)
    except (serial.SerialException, OSError, ValueError) as exc:
        raise SourceError(f"cannot open serial port {port!r}: {exc}") from exc


# --------------------------------------------------------------------------- command


def run(args: argparse.Namespace) -> int:
    outputs = [args.output is not None, args.serial is not None]
    if sum(outputs) != 1:
        raise SceneError("give exactly one of -o/--output FILE and --serial PORT")
    forever = args.seconds == 0
    if forever and args.serial is None:
        raise SceneError("--seconds 0 (stream forever) needs --serial")
    if not forever and not (args.seconds > 0 and math.isfinite(args.seconds)):
        raise SceneError(f"--seconds must be > 0, got {args.seconds}")
    if forever and args.truth is not None:
        raise SceneError("--truth needs a finite --seconds")

    em = ErrorModel.preset(args.noise) if args.noise is not None else None
    scene = build_scene(args.scene, seed=args.seed, variant=args.variant, error_model=em)
    node_id = args.node if args.node is not None else _first_node(scene.site)
    scene.node(node_id)
    trajectory = parse_path(
        args.path, scene.true_site(), node_id=node_id, speed_mm_s=args.speed, gait=args.gait
    )
    config = X2Config(
        motor_hz=args.motor_hz,
        ct_frequency=not args.no_ct_freq,
        garbage_rate=args.garbage,
        power_on_frames=args.power_on,
    )
    run_seed = args.run_seed if args.run_seed is not None else args.seed
    emulator = X2Emulator(scene, node_id, trajectory, run_seed, config)
    seconds = None if forever else float(args.seconds)

    if args.site_out is not None:
        Path(args.site_out).write_text(json.dumps(site_document(scene.site), indent=2) + "\n")
    if args.truth is not None:
        assert seconds is not None
        write_truth_csv(Path(args.truth), trajectory, seconds, args.truth_rate)

    if args.serial is not None:
        port = _open_serial(args.serial)
        try:
            n_rec, n_bytes = stream_paced(port, emulator.records(seconds))
        finally:
            port.close()
        _summary(f"streamed {n_rec} records, {n_bytes} bytes to {args.serial}", emulator)
        return 0

    if args.output == "-":
        n_rec, n_bytes = _write(sys.stdout.buffer, emulator, seconds, args.raw)
        _summary(f"wrote {n_rec} records, {n_bytes} bytes to stdout", emulator)
        return 0
    path = Path(args.output)
    try:
        with path.open("wb") as fh:
            n_rec, n_bytes = _write(fh, emulator, seconds, args.raw)
    except OSError as exc:
        raise CaptureError(f"cannot write {path}: {exc.strerror or exc}") from exc
    _summary(f"wrote {n_rec} records, {n_bytes} bytes to {path}", emulator)
    return 0


def _first_node(site: Site) -> str:
    if not site.nodes:
        raise SceneError(f"site {site.name!r} has no nodes; cannot simulate")
    return site.nodes[0].id


def _write(fh: BinaryIO, emulator: X2Emulator, seconds: float | None, raw: bool) -> tuple[int, int]:
    n_rec = n_bytes = 0
    for t_us, payload in emulator.records(seconds):
        data = payload if raw else encode_record(t_us, payload)
        fh.write(data)
        n_rec += 1
        n_bytes += len(data)
    fh.flush()
    return n_rec, n_bytes


def _summary(text: str, emulator: X2Emulator) -> None:
    c = emulator.counts
    print(
        f"lidar-ips sim: {text} ({c.packets} packets, {c.ring_starts} ring starts, "
        f"{c.samples} samples, {c.garbage_bytes} garbage bytes)",
        file=sys.stderr,
    )

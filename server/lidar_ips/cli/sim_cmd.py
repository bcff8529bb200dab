"""``lidar-ips sim``: a simulated X2 node in a scene, written as a capture or to a serial port.

Examples::

    lidar-ips sim --scene paper-room --node cart-1 --path static:M --seconds 10 -o m.x2t
    lidar-ips sim --path "line:N,L" --speed 1400 --gait -o walk.x2t --truth walk.csv
    lidar-ips sim --variant flush+e-left --seed 4 --site-out site.json -o - > s.x2t
    lidar-ips sim --path static:M --raw -o m.bin
    lidar-ips sim --path "loop:N,L,G,H" --serial /dev/pts/5   # until Ctrl-C

Output: ``.x2t`` timed records (``lidar_ips.core.capture``) or, with ``--raw``, the bare
byte stream. ``--serial`` sends the raw bytes to a port at 115200 baud, paced in real time
by the records' timestamps, so the gateway sees what it would see from a real X2.
``--truth`` writes the true pose at ``--truth-rate`` Hz; ``--site-out`` the scene's
*surveyed* site document (what an operator would enter), not the truth.

``--seconds S`` (> 0) is the capture length; omitted, 10 s to a file and, with ``--serial``,
until Ctrl-C. Every file output (``-o``, ``--truth``, ``--site-out``) is replaced only when
the whole run has succeeded (``lidar_ips.outputs``); Ctrl-C leaves them as they were.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Any, BinaryIO, Protocol, TextIO

import numpy as np

from lidar_ips.cli.args import (
    EXIT_OK,
    SEED_MAX,
    Interrupted,
    add_parser,
    number,
    output_path,
    positive_float,
    probability,
    progress,
    seconds,
    seed,
)
from lidar_ips.core.capture import encode_record
from lidar_ips.core.site import Site
from lidar_ips.core.x2 import BAUD_RATE
from lidar_ips.errors import SceneError, SourceError, UsageError
from lidar_ips.outputs import STDIO_PATH, OutputSet, check_outputs
from lidar_ips.sim.error_model import ErrorModel
from lidar_ips.sim.scenes import build_scene, scene_names
from lidar_ips.sim.trajectories import DEFAULT_SPEED_MM_S, Trajectory, parse_path
from lidar_ips.sim.x2_emulator import X2Config, X2Emulator
from lidar_ips.site_document import site_to_document

logger = logging.getLogger(__name__)


class _Writable(Protocol):
    def write(self, data: bytes, /) -> int | None: ...
    def flush(self) -> None: ...


DEFAULT_FILE_SECONDS = 10.0
"""Capture length written to a file when ``--seconds`` is omitted."""


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = add_parser(
        subparsers,
        "sim",
        help="simulate an X2 node in a scene (capture file or serial port)",
        description="A simulated X2 node in a scene, written as a capture (.x2t or raw "
        "bytes) or streamed in real time to a serial port.",
        epilog="Path syntax: static[:ID|:X,Y] | line:P,Q[,...] | loop:P,Q,...  | "
        "turn[:ID|:X,Y], options after ';' (speed= mm/s, accel= mm/s^2, dwell= s, wait= s, "
        "heading= deg, rate= deg/s, gait). See docs/simulator.md.\n"
        "Outputs are replaced only when the run succeeds; exit status as in docs/cli.md.",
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
        "e-left, e-bottom, pessimistic, ideal; default: nominal)",
    )
    scene.add_argument(
        "--seed",
        type=seed,
        default=0,
        help=f"installation seed, 0..{SEED_MAX}: survey errors, biases",
    )
    scene.add_argument(
        "--run-seed",
        type=seed,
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
    motion.add_argument("--path", default="static", help="trajectory")
    motion.add_argument(
        "--speed",
        type=positive_float("mm/s"),
        default=DEFAULT_SPEED_MM_S,
        metavar="MM_S",
        help="walking speed, mm/s",
    )
    motion.add_argument("--gait", action="store_true", help="add the walking gait")
    motion.add_argument(
        "--seconds",
        type=seconds,
        default=None,
        metavar="S",
        help=f"capture length, s (> 0; default: {DEFAULT_FILE_SECONDS:g} s to a file, "
        "until Ctrl-C with --serial)",
    )
    x2 = p.add_argument_group("X2 and node")
    x2.add_argument(
        "--motor-hz",
        type=number("Hz", ge=1.0, le=12.0),
        default=6.0,
        metavar="HZ",
        help="revolution rate, Hz (1..12; the X2 runs 5..8)",
    )
    x2.add_argument(
        "--no-ct-freq",
        action="store_true",
        help="leave CT bits 7..1 of ring-start packets zero (no frequency)",
    )
    x2.add_argument(
        "--garbage",
        type=probability,
        default=0.0,
        metavar="RATE",
        help="probability per packet (0..1) of 1..16 garbage bytes after it",
    )
    x2.add_argument(
        "--power-on",
        action="store_true",
        help="start with the power-on device-info and A5 5A 05 00 00 40 81 frames",
    )
    out = p.add_argument_group("output (exactly one of -o and --serial)")
    out.add_argument(
        "-o",
        "--output",
        type=output_path,
        default=None,
        metavar="FILE",
        help="capture file (.x2t records, or raw bytes with --raw); '-' for stdout "
        "(default: none, then --serial)",
    )
    out.add_argument("--raw", action="store_true", help="write a raw .bin stream, no records")
    out.add_argument(
        "--serial",
        default=None,
        metavar="PORT",
        help="stream in real time to a serial port, 115200 baud (default: none, then -o)",
    )
    out.add_argument(
        "--truth",
        type=output_path,
        default=None,
        metavar="CSV",
        help="write the true pose track: t_s (s), x_mm, y_mm (mm), heading_deg (deg) "
        "(default: not written)",
    )
    out.add_argument(
        "--truth-rate",
        type=positive_float("Hz", le=10_000.0),
        default=100.0,
        metavar="HZ",
        help="truth CSV rate, Hz",
    )
    out.add_argument(
        "--site-out",
        type=output_path,
        default=None,
        metavar="JSON",
        help="write the surveyed site document, what `locate --site` takes (default: not written)",
    )
    p.set_defaults(func=run)


# --------------------------------------------------------------------------- documents


def site_document(site: Site) -> dict[str, Any]:
    """The site as the JSON mapping of a site document (``docs/site.schema.json``),
    validated on the way out (``lidar_ips.site_document.site_to_document``)."""
    return site_to_document(site)


def write_truth_csv(out: TextIO, trajectory: Trajectory, seconds: float, rate_hz: float) -> int:
    """The true pose at ``rate_hz`` over [0, seconds): rows ``t_s,x_mm,y_mm,heading_deg``."""
    if not rate_hz > 0:
        raise SceneError(f"--truth-rate must be > 0 Hz, got {rate_hz}")
    t = np.arange(0.0, seconds, 1.0 / rate_hz)
    x, y, h = trajectory.pose(t)
    w = csv.writer(out)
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
    counter: list[int] | None = None,
) -> tuple[int, int]:
    """Write each record's payload when the wall clock reaches its ``t_us``.

    Returns (records, bytes) written; ``counter`` ([records, bytes]) follows them as they
    go, for a summary after a Ctrl-C. A writer that falls behind does not sleep; it
    catches up as fast as the port takes the bytes.
    """
    start = clock()
    count = [0, 0] if counter is None else counter
    for t_us, payload in records:
        delay = start + t_us / 1e6 - clock()
        if delay > 0:
            sleep(delay)
        port.write(payload)
        port.flush()
        count[0] += 1
        count[1] += len(payload)
    return count[0], count[1]


def _open_serial(port: str) -> Any:
    import serial  # pyserial: shell only, never in core/ or sim/

    try:
        return serial.Serial(port, BAUD_RATE)
    except (serial.SerialException, OSError, ValueError) as exc:
        raise SourceError(f"cannot open serial port {port!r}: {exc}") from exc


# --------------------------------------------------------------------------- command


def run(args: argparse.Namespace) -> int:
    if (args.output is None) == (args.serial is None):
        raise UsageError("give exactly one of -o/--output FILE and --serial PORT")
    forever = args.seconds is None and args.serial is not None
    if forever and args.truth is not None:
        raise UsageError("--truth with --serial needs --seconds (a streamed run has no end)")
    outputs = [("-o/--output", args.output), ("--truth", args.truth)]
    outputs += [("--site-out", args.site_out)]
    check_outputs(outputs, [("--serial", args.serial)])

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
    seconds_: float | None = None
    if not forever:
        seconds_ = DEFAULT_FILE_SECONDS if args.seconds is None else float(args.seconds)

    with OutputSet() as outs, progress("sim", unit="s", total=seconds_) as bar:
        if args.site_out is not None:
            doc = json.dumps(site_document(scene.site), indent=2) + "\n"
            outs.write("--site-out", args.site_out, doc)
        if args.truth is not None:
            assert seconds_ is not None
            write_truth_csv(outs.text("--truth", args.truth), trajectory, seconds_, args.truth_rate)
        records = _ticking(emulator.records(seconds_), bar)
        counter = [0, 0]
        if args.serial is not None:
            port = _open_serial(args.serial)
            try:
                stream_paced(port, records, counter=counter)
            except KeyboardInterrupt:
                outs.commit()  # --site-out: the scene is complete whenever streaming stops
                raise Interrupted(
                    f"streamed {counter[0]} records, {counter[1]} bytes to {args.serial}"
                    + _kept(outs)
                ) from None
            finally:
                port.close()
            outs.commit()
            where = args.serial
        else:
            fh = outs.binary("-o/--output", args.output)
            try:
                _write(fh, records, args.raw, counter)
            except KeyboardInterrupt:
                left = "" if args.output == STDIO_PATH else "; every output left as it was"
                raise Interrupted(
                    f"after {counter[0]} records ({counter[1]} bytes){left}"
                ) from None
            outs.commit()
            where = "stdout" if args.output == STDIO_PATH else args.output
    verb = "streamed" if args.serial is not None else "wrote"
    _summary(f"{verb} {counter[0]} records, {counter[1]} bytes to {where}", emulator)
    return EXIT_OK


def _kept(outs: OutputSet) -> str:
    return f"; wrote {', '.join(outs.committed)}" if outs.committed else ""


def _ticking(records: Iterable[tuple[int, bytes]], bar: Any) -> Iterator[tuple[int, bytes]]:
    """``records`` unchanged; ``bar`` follows their capture time (s)."""
    shown = 0.0
    for t_us, payload in records:
        t = t_us / 1e6
        if t - shown >= 0.1:
            bar.update(t - shown)
            shown = t
        yield t_us, payload


def _first_node(site: Site) -> str:
    if not site.nodes:
        raise SceneError(f"site {site.name!r} has no nodes; cannot simulate")
    return site.nodes[0].id


def _write(
    fh: BinaryIO, records: Iterable[tuple[int, bytes]], raw: bool, counter: list[int]
) -> None:
    """Write ``records`` (raw payloads or ``.x2t`` records); ``counter``: [records, bytes]."""
    for t_us, payload in records:
        data = payload if raw else encode_record(t_us, payload)
        fh.write(data)
        counter[0] += 1
        counter[1] += len(data)
    fh.flush()


def _summary(text: str, emulator: X2Emulator) -> None:
    c = emulator.counts
    print(
        f"lidar-ips sim: {text} ({c.packets} packets, {c.ring_starts} ring starts, "
        f"{c.samples} samples, {c.garbage_bytes} garbage bytes)",
        file=sys.stderr,
    )

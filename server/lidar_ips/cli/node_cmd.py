"""``lidar-ips node ACTION``: a host as a node of a gateway (``stream``), node registration.

Examples::

    lidar-ips node stream --gateway ws://127.0.0.1:8000 --node cart-1 --token T walk.x2t
    lidar-ips node stream --gateway ws://gw:8000 --node cart-1 --token T walk.x2t --realtime
    LIDAR_IPS_NODE_TOKEN=T lidar-ips node stream --gateway wss://gw --node pi-1 \
        --serial /dev/ttyUSB0

``stream`` is the reference client of the node ingest protocol (docs/protocol.md): it
replays a capture (``.x2t``, or a raw ``.bin``) or forwards an X2 on a serial port to the
gateway, reconnecting and resending as the firmware does. A capture goes as fast as the
gateway acknowledges unless ``--realtime``; a serial port is read until ``--seconds`` or
Ctrl-C. It ends with one summary line; exit status 0 when the gateway acknowledged every
frame, 1 when some were not, 2 for bad usage or credentials (the gateway refused the token
or the node), 130 on Ctrl-C.

Each action registers itself from ``_ACTIONS`` (``register_<action>(subparsers)``), so
another (``node add``) is one function away.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import sys
from collections.abc import Callable
from typing import TypeAlias

from lidar_ips.cli.args import positive_int, seconds
from lidar_ips.errors import NodeLinkError, SourceError
from lidar_ips.ingest.node_client import NodeClient, NodeClientConfig
from lidar_ips.ingest.node_sources import NodeSource, capture_source, serial_source

TOKEN_ENV = "LIDAR_IPS_NODE_TOKEN"
"""Where ``--token`` is read from when not given (keeps it out of the process list)."""

_Subparsers: TypeAlias = "argparse._SubParsersAction[argparse.ArgumentParser]"


def register(subparsers: _Subparsers) -> None:
    p = subparsers.add_parser(
        "node",
        help="act as a node of a gateway (stream a capture or a serial X2)",
        description=__doc__.split("\n\n")[0] if __doc__ else None,
    )
    actions = p.add_subparsers(dest="node_action", metavar="ACTION")
    for add in _ACTIONS:
        add(actions)

    def usage(args: argparse.Namespace) -> int:
        p.print_help(sys.stderr)
        return 2

    p.set_defaults(func=usage)


# --------------------------------------------------------------------------- stream


def register_stream(actions: _Subparsers) -> None:
    p = actions.add_parser(
        "stream",
        help="stream a capture or a serial X2 to a gateway (reference client)",
        description=__doc__.split("\n\n")[2] if __doc__ else None,
        epilog="Reconnects with back-off (0.5 s doubling to 30 s, +-25 % jitter); stops "
        "at once when the gateway refuses the token, the node or the protocol version. "
        "See docs/protocol.md, 'Reference client'.",
    )
    p.add_argument("--gateway", required=True, metavar="URL", help="ws://HOST:PORT or wss://")
    p.add_argument("--node", required=True, metavar="ID", help="the node's registered id")
    p.add_argument(
        "--token",
        default=None,
        metavar="T",
        help=f"the node's token (default: ${TOKEN_ENV})",
    )
    src = p.add_argument_group("source (one of)")
    src.add_argument("file", nargs="?", default=None, metavar="FILE", help=".x2t or raw .bin")
    src.add_argument(
        "--serial", default=None, metavar="PORT", help="an X2 on a serial port (default: read FILE)"
    )
    p.add_argument(
        "--realtime",
        action="store_true",
        help="replay a capture at its own pace (default: as fast as the gateway acks)",
    )
    p.add_argument(
        "--seconds",
        type=seconds,
        default=None,
        metavar="N",
        help="stop after N s of capture time, or of reading the port (> 0; default: the "
        "whole file, or until Ctrl-C)",
    )
    p.add_argument(
        "--baud",
        type=positive_int("baud rate"),
        default=115200,
        help="serial baud rate (default: 115200)",
    )
    p.add_argument(
        "--record",
        default=None,
        metavar="X2T",
        help="also record the serial port to a capture (default: no recording)",
    )
    p.add_argument(
        "--final-ack-timeout",
        type=float,
        default=10.0,
        metavar="S",
        help="at the end, wait this long for the last acknowledgement (10)",
    )
    p.set_defaults(func=run_stream)


def _source(args: argparse.Namespace) -> NodeSource:
    if (args.file is None) == (args.serial is None):
        raise SourceError("give exactly one source: a capture FILE or --serial PORT")
    if args.seconds is not None and not (args.seconds > 0 and math.isfinite(args.seconds)):
        raise SourceError(f"--seconds must be > 0, got {args.seconds}")
    if args.serial is not None:
        if args.realtime:
            raise SourceError("--realtime is for captures; a serial port is always real time")
        return serial_source(
            args.serial, baudrate=args.baud, seconds=args.seconds, record_to=args.record
        )
    if args.record is not None:
        raise SourceError("--record is for --serial (a capture is already recorded)")
    return capture_source(args.file, realtime=args.realtime, seconds=args.seconds)


def run_stream(args: argparse.Namespace) -> int:
    token = args.token if args.token is not None else os.environ.get(TOKEN_ENV)
    if not token:
        raise NodeLinkError(f"no node token: give --token or set {TOKEN_ENV}")
    if not args.final_ack_timeout >= 0:
        raise NodeLinkError(f"--final-ack-timeout must be >= 0, got {args.final_ack_timeout}")
    client = NodeClient(
        NodeClientConfig(
            gateway=args.gateway,
            node_id=args.node,
            token=token,
            final_ack_timeout_s=args.final_ack_timeout,
        )
    )
    source = _source(args)
    try:
        summary = asyncio.run(client.run(source))
    except KeyboardInterrupt:
        print(f"lidar-ips node stream: interrupted: {client.summary().line()}", file=sys.stderr)
        return 130
    print(f"lidar-ips node stream: {summary.line()}", file=sys.stderr)
    return 0 if summary.complete else 1


# --------------------------------------------------------------------------- add


def register_add(actions: _Subparsers) -> None:
    p = actions.add_parser(
        "add",
        help="register a node with the gateway's database and print its token (shown once)",
        description="Register node ID (or give a node of a site document its token) in the "
        "database the gateway's settings name, and print the token the node streams with. "
        "A node already registered is refused: its token can only be rotated (REST API).",
    )
    p.add_argument("node_id", metavar="ID", help="node id (as in the site document)")
    p.add_argument("--site", default=None, help="the site the node is in (default: none yet)")
    p.add_argument(
        "--heading",
        type=float,
        default=None,
        metavar="DEG",
        help="room bearing of the X2's 0-degree mark, deg (default: free, found by the engine)",
    )
    p.add_argument(
        "--config",
        default=None,
        metavar="FILE",
        help="TOML settings file (default: $LIDAR_IPS_CONFIG, else none)",
    )
    p.set_defaults(func=_add)


def _add(args: argparse.Namespace) -> int:
    from lidar_ips.credentials import new_node_token
    from lidar_ips.settings import load_settings
    from lidar_ips.storage import repository as repo
    from lidar_ips.storage.database import create_engine, session_maker
    from lidar_ips.storage.migrate import prepare

    if args.heading is not None and not math.isfinite(args.heading):
        raise SourceError(f"--heading must be a finite number of degrees, got {args.heading}")
    settings = load_settings(args.config)
    token = new_node_token()

    async def work() -> None:
        engine = create_engine(settings.resolved_database_url)
        try:
            await prepare(engine)
            async with session_maker(engine)() as db:
                site_id = None
                if args.site is not None:
                    site_id = (await repo.get_site(db, args.site)).id
                await repo.register_node(
                    db, args.node_id, token.digest, site_id=site_id, heading_deg=args.heading
                )
                await db.commit()
        finally:
            await engine.dispose()

    settings.data_dir.mkdir(parents=True, exist_ok=True)
    asyncio.run(work())
    print(token.secret)
    print(
        f"lidar-ips node add: node {args.node_id!r} registered; its token is shown only now "
        f"(give it to the node: lidar-ips node stream --token, or the firmware's console)",
        file=sys.stderr,
    )
    return 0


_ACTIONS: tuple[Callable[[_Subparsers], None], ...] = (register_stream, register_add)
"""The ``node`` actions, in ``--help`` order."""

"""``lidar-ips serve``, ``lidar-ips demo`` and ``lidar-ips admin create-key``.

``serve`` is the production entry point: the gateway under uvicorn with settings from
``--config FILE`` and ``LIDAR_IPS_*`` (``docs/deployment.md``), optionally loading a site
document and a calibration at start, attaching an X2 wired to this machine (``--serial PORT
--node ID``) or simulated nodes (``--simulate N``). ``demo`` is ``serve`` with everything a
first look needs: a data folder of its own, the simulated paper room with a calibration made
on the spot (the installer's procedure on simulated captures, kept for the next run), three
simulated nodes walking it in real time through the ingest protocol a real node speaks, and
an admin key printed for the API pages. Both stop cleanly on Ctrl-C (exit 130) or SIGTERM
(exit 0), or after ``--seconds N`` (exit 0): every accepted pose is written first.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import signal
import sys
import time
from collections.abc import Callable, Coroutine
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lidar_ips import __version__
from lidar_ips.cli.args import (
    EXIT_OK,
    add_parser,
    existing_file,
    nonneg_int,
    positive_int,
    seconds,
)
from lidar_ips.credentials import Role, new_api_key, new_node_token
from lidar_ips.errors import LidarIpsError, NodeLinkError, SettingsError, UsageError

log = logging.getLogger(__name__)

DEMO_DATA_DIR = Path("data/demo")
DEMO_NODES = ("cart-1", "cart-2", "cart-3")
DEMO_SEED = 7
SIM_SCENE = "paper-room"


def _config_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config",
        type=Path,
        metavar="FILE",
        help="TOML settings file (default: $LIDAR_IPS_CONFIG, else none)",
    )


def _listen_options(p: argparse.ArgumentParser, port_default: str) -> None:
    p.add_argument("--host", default=None, help="address to bind (default: the setting, 127.0.0.1)")
    p.add_argument(
        "--port",
        type=nonneg_int("port", le=65535),
        default=None,
        help=f"TCP port, 0 for any free one (default: {port_default})",
    )
    p.add_argument(
        "--seconds",
        type=seconds,
        default=None,
        help="stop after this many seconds (default: run until Ctrl-C or SIGTERM)",
    )


def register(sub: Any) -> None:
    p = add_parser(sub, "serve", help="run the gateway (REST API, node ingest, live push)")
    _config_option(p)
    _listen_options(p, "the setting, 8000")
    p.add_argument(
        "--site",
        type=existing_file(),
        default=None,
        metavar="SITE",
        help="load or update a site from this site document at start (default: none)",
    )
    p.add_argument(
        "--calibration",
        type=existing_file(),
        default=None,
        metavar="CAL",
        help="upload this calibration document for --site and put it in force (default: none)",
    )
    p.add_argument(
        "--serial",
        default=None,
        metavar="PORT",
        help="attach an X2 wired to this machine as node --node (default: none)",
    )
    p.add_argument("--node", default=None, metavar="ID", help="node id of --serial (default: none)")
    p.add_argument(
        "--simulate",
        type=nonneg_int("simulated nodes", le=500),
        default=0,
        metavar="N",
        help="attach N simulated nodes walking the simulated paper room (default: 0)",
    )
    p.set_defaults(func=_serve)

    d = add_parser(
        sub,
        "demo",
        help="the gateway with the simulated paper room, a calibration and 3 walking nodes",
    )
    _listen_options(d, "8000")
    d.add_argument(
        "--data-dir",
        type=Path,
        default=DEMO_DATA_DIR,
        help=f"the demo's own data folder (default: {DEMO_DATA_DIR})",
    )
    d.add_argument(
        "--nodes",
        type=positive_int("simulated nodes", le=500),
        default=len(DEMO_NODES),
        help=f"simulated nodes (default: {len(DEMO_NODES)})",
    )
    d.set_defaults(func=_demo)

    a = add_parser(sub, "admin", help="manage API keys")
    _config_option(a)
    asub = a.add_subparsers(dest="admin_action", metavar="ACTION", required=True)
    ck = asub.add_parser("create-key", help="create an API key and print it (shown once)")
    ck.add_argument(
        "--role",
        required=True,
        choices=[r.name for r in Role],
        help="viewer reads; operator also calibrates and edits sites; admin also manages",
    )
    ck.add_argument("--name", default="cli", help="a label for the key (default: cli)")
    ck.set_defaults(func=_create_key)


# --------------------------------------------------------------------------- settings


def _load(args: argparse.Namespace, **overrides: Any) -> Any:
    from lidar_ips.cli.db_cmd import _settings

    for name in ("host", "port"):
        value = getattr(args, name, None)
        if value is not None:
            overrides[name] = value
    return _settings(args, **overrides)


def _configure_logging(settings: Any) -> None:
    level = getattr(logging, str(settings.log_level).upper(), logging.INFO)
    logging.getLogger("lidar_ips").setLevel(level)


# --------------------------------------------------------------------------- plan


@dataclass
class Plan:
    """What to set up once the gateway listens, and what to attach to it."""

    site_doc: Path | None = None
    site: Any = None  # a core Site to import (the demo's simulated installation)
    calibration_doc: dict[str, Any] | None = None
    serial: str | None = None
    serial_node: str | None = None
    simulate: list[str] = field(default_factory=list)
    sim_seed: int = DEMO_SEED
    admin_key: bool = False
    printed: list[str] = field(default_factory=list)


async def _setup(gw: Any, plan: Plan) -> tuple[str | None, dict[str, str]]:
    """Import the site and calibration, register the nodes; (admin key, tokens by node)."""
    from lidar_ips import calibration_document
    from lidar_ips.site_document import load_site
    from lidar_ips.storage import repository as repo

    site = plan.site if plan.site is not None else None
    if plan.site_doc is not None:
        site = load_site(plan.site_doc)
    tokens: dict[str, str] = {}
    key: str | None = None
    async with gw.sessions() as db:
        site_row = None
        if site is not None:
            site_row, revisions = await repo.import_site(db, site, author="serve")
            log.info("site %s loaded (%d reference revisions)", site.name, revisions)
        if plan.calibration_doc is not None:
            if site_row is None or site is None:
                raise UsageError("--calibration needs --site (the site it was made for)")
            cal = calibration_document.parse_calibration_bytes(
                json.dumps(plan.calibration_doc).encode(), source="calibration"
            )
            _, warnings = calibration_document.calibration_for_site(cal, site)
            for w in warnings:
                print(f"lidar-ips: warning: calibration: {w}", file=sys.stderr)
            row = await repo.add_calibration(
                db, site_row.id, plan.calibration_doc, label="at start", source="upload"
            )
            await repo.apply_calibration(db, site_row.id, row.id, author="serve")
        nodes = list(plan.simulate) + ([plan.serial_node] if plan.serial_node else [])
        for name in nodes:
            if site_row is None or site is None:
                raise UsageError("attached nodes need a site: give --site")
            tok = new_node_token()
            template = site.nodes[0] if site.nodes else None
            try:
                node = await repo.get_node(db, name)
                await repo.rotate_node_token(db, name, tok.digest)
                node.site_id = site_row.id
            except LidarIpsError:
                await repo.register_node(
                    db,
                    name,
                    tok.digest,
                    site_id=site_row.id,
                    heading_deg=None if template is None else template.heading_deg,
                )
            tokens[name] = tok.secret
        if plan.admin_key:
            k = new_api_key()
            await repo.create_api_key(
                db, name="demo", prefix=k.key_id, key_hash=k.digest, role=Role.admin.name
            )
            key = k.secret
        await db.commit()
    return key, tokens


def _attach(plan: Plan, state: dict[str, Any]) -> Callable[[Any, str], Coroutine[Any, Any, None]]:
    async def attach(gw: Any, ws_base: str) -> None:
        from lidar_ips.ingest.node_client import NodeClient, NodeClientConfig
        from lidar_ips.ingest.node_sources import serial_source
        from lidar_ips.ingest.sim_source import simulated_node_chunks, walking_paths

        key, tokens = await _setup(gw, plan)
        state["key"] = key
        state["ready"] = True
        if key is not None:
            print(f"  admin API key (shown once): {key}", flush=True)
        clients = []
        for name, path in zip(plan.simulate, walking_paths(len(plan.simulate)), strict=True):
            source = simulated_node_chunks(
                SIM_SCENE, name, path, plan.sim_seed, realtime=True, scene_node="cart-1"
            )
            clients.append(
                (name, NodeClient(NodeClientConfig(ws_base, name, tokens[name])), source)
            )
            print(f"  simulated node {name}: {path}", flush=True)
        if plan.serial is not None and plan.serial_node is not None:
            src = serial_source(plan.serial)
            name = plan.serial_node
            clients.append((name, NodeClient(NodeClientConfig(ws_base, name, tokens[name])), src))
            print(f"  node {name}: the X2 on {plan.serial}", flush=True)

        async def one(name: str, client: Any, source: Any) -> None:
            try:
                await client.run(source)
            except NodeLinkError as exc:
                log.error("node %s: %s", name, exc)

        tasks = [asyncio.create_task(one(n, c, s)) for n, c, s in clients]
        try:
            while True:
                await asyncio.sleep(10)
                _report(gw)
        finally:
            for t in tasks:
                t.cancel()
            for t in tasks:
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await t

    return attach


def _report(gw: Any) -> None:
    """One line per live node: poses, the last one, its quality."""
    for name, s in sorted(gw.nodes.sessions.items()):
        p = s.last_pose
        where = "no pose yet"
        if p is not None and p.get("x_mm") is not None:
            where = f"at ({p['x_mm']:.0f}, {p['y_mm']:.0f}) mm, sigma {p['sigma_mm']:.1f} mm"
        quality = p["quality"] if p is not None else "-"
        print(f"  {name}: {s.poses_published} poses, {where}, {quality}", flush=True)


def _run(settings: Any, plan: Plan, seconds_: float | None, banner: Callable[[str], None]) -> int:
    from lidar_ips.api.server import run_gateway

    state: dict[str, Any] = {}
    attach = _attach(plan, state)
    if settings.engine == "positioning":
        _warm_up_kernels()
    try:
        import uvloop

        with asyncio.Runner(loop_factory=uvloop.new_event_loop) as runner:
            stop = runner.run(run_gateway(settings, attach, seconds=seconds_, on_listening=banner))
    except OSError as exc:
        raise SettingsError(
            f"cannot listen on {settings.host}:{settings.port}: {exc.strerror or exc}"
        ) from exc
    if stop == signal.SIGINT:
        print("lidar-ips: stopped (Ctrl-C); every accepted pose was written", file=sys.stderr)
        return 130
    print("lidar-ips: stopped; every accepted pose was written", file=sys.stderr)
    return EXIT_OK


def _warm_up_kernels() -> None:
    """Compile (or load from the cache) the engine's kernels before the first node's
    revolution, which would otherwise pay it (seconds on a cold cache, docs/deployment.md)."""
    from lidar_ips.core._jit import warm_up

    done = warm_up()
    compiled = sum(k.how == "compiled" for k in done.kernels)
    log.info(
        "engine kernels ready in %.2f s (%d compiled, cache folder %s)",
        done.total_s,
        compiled,
        done.cache_dir,
    )


# --------------------------------------------------------------------------- commands


def _serve(args: argparse.Namespace) -> int:
    if (args.serial is None) != (args.node is None):
        raise UsageError("--serial PORT and --node ID go together")
    if args.calibration is not None and args.site is None:
        raise UsageError("--calibration needs --site (the site it was made for)")
    settings = _load(args)
    _configure_logging(settings)
    plan = Plan(serial=args.serial, serial_node=args.node)
    if args.site is not None:
        plan.site_doc = Path(args.site)
    if args.calibration is not None:
        from lidar_ips import calibration_document

        plan.calibration_doc = json.loads(Path(args.calibration).read_text(encoding="utf-8"))
        calibration_document.load_calibration(args.calibration)  # checked before start
    if args.simulate:
        from lidar_ips.sim.scenes import build_scene

        if plan.site_doc is None:
            plan.site = build_scene(SIM_SCENE, seed=plan.sim_seed).site
        plan.simulate = [f"sim-{i + 1}" for i in range(args.simulate)]

    def banner(base: str) -> None:
        print(f"lidar-ips {__version__} gateway on {base}", flush=True)
        print(f"  floor plan: {base}/   API docs: {base}/docs   health: {base}/healthz")

    return _run(settings, plan, args.seconds, banner)


def _demo_calibration(data_dir: Path, site: Any) -> dict[str, Any]:
    """The demo room's calibration: made once from simulated captures, then kept."""
    path = data_dir / "demo-calibration.json"
    if path.exists():
        doc: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
        return doc
    from lidar_ips.cli.calibrate_cmd import collect
    from lidar_ips.core.calibration import calibrate
    from lidar_ips.outputs import OutputSet
    from lidar_ips.sim.scenes import build_scene
    from lidar_ips.sim.trajectories import parse_path
    from lidar_ips.sim.x2_emulator import render

    print("  calibrating the demo room (once): 3 s on marks N, L, G, H and a 15 s walk")
    scene = build_scene(SIM_SCENE, seed=DEMO_SEED)
    caps = data_dir / "demo-captures"
    caps.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()

    def capture(name: str, path: str, secs: float) -> str:
        traj = parse_path(path, scene.site, node_id="cart-1")
        out = caps / f"{name}.x2t"
        out.write_bytes(render(scene, "cart-1", traj, secs, seed=DEMO_SEED).x2t_bytes())
        return str(out)

    points = [(p, capture(p, f"static:{p}", 3.0)) for p in ("N", "L", "G", "H")]
    walk = capture("walk", "loop:N,L,G,H;speed=1000;dwell=0", 15.0)
    cal = calibrate(site, *collect(site, points, [walk], "cart-1"), method="joint")
    doc = cal.to_document()
    with OutputSet() as outs:
        outs.write("demo calibration", str(path), json.dumps(doc, indent=2) + "\n")
        outs.commit()
    print(f"  calibration done in {time.monotonic() - t0:.0f} s, kept in {path}")
    return doc


def _demo(args: argparse.Namespace) -> int:
    from lidar_ips.sim.scenes import build_scene

    data_dir: Path = args.data_dir
    data_dir.mkdir(parents=True, exist_ok=True)
    settings = _load(args, data_dir=data_dir)
    _configure_logging(settings)
    site = build_scene(SIM_SCENE, seed=DEMO_SEED).site
    n = int(args.nodes)
    names = list(DEMO_NODES[:n]) + [f"cart-{i + 1}" for i in range(len(DEMO_NODES), n)]
    plan = Plan(
        site=site,
        calibration_doc=_demo_calibration(data_dir, site),
        simulate=names,
        admin_key=True,
    )

    def banner(base: str) -> None:
        print(f"lidar-ips {__version__} demo gateway on {base} (data in {data_dir})", flush=True)
        print(f"  API docs: {base}/docs   live poses: ws{base[4:]}/api/v1/ws/poses")
        print(f"  floor plan: {base}/ (sign in with the admin key below); Ctrl-C stops", flush=True)

    return _run(settings, plan, args.seconds, banner)


def _create_key(args: argparse.Namespace) -> int:
    from lidar_ips.storage import repository as repo
    from lidar_ips.storage.database import create_engine, session_maker
    from lidar_ips.storage.migrate import prepare

    settings = _load(args)
    key = new_api_key()

    async def work() -> None:
        engine = create_engine(settings.resolved_database_url)
        try:
            await prepare(engine)
            async with session_maker(engine)() as db:
                await repo.create_api_key(
                    db, name=args.name, prefix=key.key_id, key_hash=key.digest, role=args.role
                )
                await db.commit()
        finally:
            await engine.dispose()

    settings.data_dir.mkdir(parents=True, exist_ok=True)
    asyncio.run(work())
    print(key.secret)
    print(
        f"lidar-ips admin: {args.role} key {key.key_id!r} ({args.name}) created; "
        "it is shown only now",
        file=sys.stderr,
    )
    return EXIT_OK

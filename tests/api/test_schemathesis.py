"""Schemathesis against the real gateway's ``/openapi.json``: generated requests for every
operation, each response checked for 5xx and against the documented status codes, content
types, headers and schemas.

The gateway runs in a thread (uvicorn on port 0, SQLite in a temporary folder) because
schemathesis calls it synchronously; the requests carry an admin key, so every role check
passes and the generated data reaches the handlers. A paper-room site and a node exist
(generated path ids rarely hit them: most generated lookups are 404s, which must be
documented too). Bounded: ``MAX_EXAMPLES`` per operation with a fixed seed, about 10 s in all.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import schemathesis
import uvicorn
from hypothesis import HealthCheck, given, seed, settings
from schemathesis.specs.openapi.checks import positive_data_acceptance

from lidar_ips.api.app import create_app
from lidar_ips.credentials import new_api_key
from lidar_ips.settings import Settings, load_settings
from lidar_ips.storage import repository as repo
from lidar_ips.storage.database import create_engine, session_maker

from ._rest import SITE

MAX_EXAMPLES = 12

# "Schema-valid request rejected" cannot hold for documents whose rules go beyond JSON
# Schema: a site document's cross-field rules (unique ids, reference spacing, the outline;
# docs/site-document.md) and the calibration document, which has no JSON Schema (its rules
# live in Calibration.from_document). Their rejections are 422s that name the field.
_DOCUMENTS = [positive_data_acceptance]
EXCLUDED: dict[tuple[str, str], list[Any]] = {
    ("POST", "/api/v1/sites"): _DOCUMENTS,
    ("PUT", "/api/v1/sites/{site}"): _DOCUMENTS,
    ("POST", "/api/v1/sites/{site}/calibrations"): _DOCUMENTS,
}


async def _seed(settings: Settings) -> str:
    """An admin key and a site with a node, through the repository (the server is up)."""
    key = new_api_key()
    engine = create_engine(settings.resolved_database_url)
    try:
        async with session_maker(engine)() as db:
            await repo.create_api_key(
                db, name="schemathesis", prefix=key.key_id, key_hash=key.digest, role="admin"
            )
            row, _ = await repo.import_site(db, SITE)
            await repo.register_node(db, "cart-1", new_api_key().digest, site_id=row.id)
            await db.commit()
    finally:
        await engine.dispose()
    return key.secret


@pytest.fixture(scope="module")
def gateway(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, str]]:
    data_dir: Path = tmp_path_factory.mktemp("schemathesis")
    settings = load_settings(environ={}, data_dir=data_dir, port=0, workers=1)
    config = uvicorn.Config(
        create_app(settings), host="127.0.0.1", port=0, log_level="warning", lifespan="on"
    )
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    while not server.started:
        if not thread.is_alive():
            raise RuntimeError("the gateway did not start")
        threading.Event().wait(0.01)
    port = server.servers[0].sockets[0].getsockname()[1]
    try:
        yield f"http://127.0.0.1:{port}", asyncio.run(_seed(settings))
    finally:
        server.should_exit = True
        thread.join(timeout=30)


@pytest.fixture(scope="module")
def api_schema(gateway: tuple[str, str]) -> Any:
    base, _ = gateway
    return schemathesis.openapi.from_url(f"{base}/openapi.json")


def _operations() -> list[tuple[str, str]]:
    """(method, path) of every HTTP operation, from the app itself (collection needs no
    server; the test then loads the schema the running gateway serves)."""
    app = create_app(load_settings(environ={}, data_dir=Path("unused")))
    return [
        (method.upper(), path) for path, item in app.openapi()["paths"].items() for method in item
    ]


@pytest.mark.parametrize(("method", "path"), _operations(), ids=str)
def test_api(method: str, path: str, api_schema: Any, gateway: tuple[str, str]) -> None:
    base, key = gateway
    operation = api_schema[path][method]
    headers = {"Authorization": f"Bearer {key}"}

    @given(case=operation.as_strategy())
    @seed(15)
    @settings(
        max_examples=MAX_EXAMPLES,
        deadline=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
    )
    def check(case: Any) -> None:
        case.call_and_validate(
            base_url=base, headers=headers, excluded_checks=EXCLUDED.get((method, path), [])
        )

    check()

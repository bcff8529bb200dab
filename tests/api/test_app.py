"""The app factory serves the floor-plan page at ``/`` beside the API, never over it."""

from __future__ import annotations

import asyncio
import re
from pathlib import Path

import httpx

from lidar_ips.api.app import WEB_DIR

from ._gateway import running_gateway

ROOT = Path(__file__).resolve().parents[2]


def test_the_page_is_served_at_the_root_and_the_api_keeps_its_paths(tmp_path: Path) -> None:
    async def main() -> None:
        async with running_gateway(tmp_path) as gw, httpx.AsyncClient(base_url=gw.base) as http:
            page = await http.get("/")
            assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
            assert '<script type="module" src="js/app.js">' in page.text
            js = await http.get("/js/app.js")
            assert js.status_code == 200
            assert "javascript" in js.headers["content-type"]
            assert (await http.get("/healthz")).json()["status"] == "ok"
            assert (await http.get("/openapi.json")).status_code == 200
            missing = await http.get("/api/v1/no-such-thing")
            assert missing.status_code == 404 and missing.json()["error"]["status"] == 404
            assert (await http.get("/api/v1/sites")).status_code == 401
            assert (await http.get("/no-such-page.js")).status_code == 404

    asyncio.run(main())


def test_every_module_the_page_imports_exists() -> None:
    """No build step: each ``import ... from "./x.js"`` must name a file of web/js."""
    assert WEB_DIR.resolve() == (ROOT / "web").resolve()
    modules = sorted((WEB_DIR / "js").glob("*.js"))
    assert {m.name for m in modules} >= {
        "api.js", "ws.js", "plan.js", "map.js", "nodes.js", "setup.js", "calibration.js",
        "history.js", "app.js",
    }  # fmt: skip
    for module in modules:
        for name in re.findall(r'from "\./([^"]+)"', module.read_text(encoding="utf-8")):
            assert (WEB_DIR / "js" / name).is_file(), f"{module.name} imports missing {name}"

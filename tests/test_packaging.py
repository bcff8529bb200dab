"""The project's outer contract: version, licence, the CLI entry point, the compose file."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from lidar_ips import __version__
from lidar_ips.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_version_flag_prints_package_version(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--version"]) == 0  # main returns the exit status, never raises it
    assert capsys.readouterr().out.strip() == f"lidar-ips {__version__}"
    assert __version__[0].isdigit()


def test_console_script_runs() -> None:
    exe = Path(sys.executable).with_name("lidar-ips")
    out = subprocess.run([str(exe), "--version"], capture_output=True, text=True, check=True)
    assert out.stdout.startswith("lidar-ips ")


def test_help_lists_the_foundation_commands(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--help"]) == 0
    text = capsys.readouterr().out
    for command in ("sim", "decode"):
        assert command in text


def test_licence_is_apache_2() -> None:
    text = (ROOT / "LICENSE").read_text()
    assert "Apache License" in text and "Version 2.0" in text


def test_compose_file_matches_the_compose_specification() -> None:
    exe = Path(sys.executable).with_name("check-jsonschema")
    out = subprocess.run(
        [str(exe), "--builtin-schema", "vendor.compose-spec", str(ROOT / "docker-compose.yml")],
        capture_output=True,
        text=True,
        check=False,
    )
    assert out.returncode == 0, out.stdout + out.stderr


def test_core_imports_no_io_frameworks() -> None:
    """The pure core never imports the shell's frameworks (STYLE.md: a pure core)."""
    banned = ("fastapi", "sqlalchemy", "serial", "pydantic", "uvicorn", "yaml", "starlette")
    for folder in ("core", "sim"):
        for path in sorted((ROOT / "server" / "lidar_ips" / folder).glob("*.py")):
            for line in path.read_text().splitlines():
                stripped = line.strip()
                if stripped.startswith(("import ", "from ")):
                    module = stripped.split()[1].split(".")[0]
                    assert module not in banned, f"{path.name} imports {module}"


def test_core_imports_numpy_numba_and_the_standard_library_only() -> None:
    """STYLE.md: ``lidar_ips/core`` imports numpy, numba (its one compiled-kernel dependency)
    and the standard library, besides itself and the package's exception tree."""
    import ast

    allowed = {"numpy", "numba", "lidar_ips"} | set(sys.stdlib_module_names)
    for path in sorted((ROOT / "server" / "lidar_ips" / "core").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                assert name.split(".")[0] in allowed, f"{path.name} imports {name}"
                if name.startswith("lidar_ips."):
                    assert name.startswith(("lidar_ips.core", "lidar_ips.errors")), name


def test_compose_secrets_have_no_defaults_and_its_commands_exist() -> None:
    import re

    import yaml

    from lidar_ips.cli import build_parser

    text = (ROOT / "docker-compose.yml").read_text()
    for var in ("POSTGRES_PASSWORD", "LIDAR_IPS_SECRET_KEY"):
        uses = re.findall(r"\$\{" + var + r"([^}]*)\}", text)
        assert uses and all(u.startswith(":?") for u in uses), (var, uses)  # required
    doc = yaml.safe_load(text)
    parser = build_parser()
    for name, service in doc["services"].items():
        command = service.get("command")
        if command is not None and name != "db":
            args = parser.parse_args(command)  # a real lidar-ips command line
            assert callable(args.func), name
    ports = doc["services"]["gateway"]["ports"]
    assert all(p.startswith("127.0.0.1:") for p in ports)  # loopback unless a proxy is added
    assert "CMD serve" in (ROOT / "Dockerfile").read_text().replace('["serve"]', "serve")


def test_the_wheel_and_the_image_carry_the_floor_plan_page(tmp_path: Path) -> None:
    """pip install . (and so the Dockerfile) ships every file the page is served from."""
    import zipfile

    out = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
         "-w", str(tmp_path), str(ROOT)],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    (wheel,) = tmp_path.glob("lidar_ips-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    web = ROOT / "web"
    served = [p for p in web.rglob("*") if p.suffix in {".html", ".css", ".svg", ".js"}]
    assert any(p.name == "index.html" for p in served)
    for path in served:
        assert f"lidar_ips/web/{path.relative_to(web).as_posix()}" in names, path
    assert "COPY web ./web" in (ROOT / "Dockerfile").read_text()

"""docker-compose.yml and the Dockerfile agree with the code they start (no Docker engine here)."""

from __future__ import annotations

import re
import shlex
import tomllib
from pathlib import Path
from urllib.parse import urlsplit

import pytest
import yaml

from client.cli import _build_parser
from service.config import Settings

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def _command(service: dict) -> list[str]:
    command = service["command"]
    return shlex.split(command) if isinstance(command, str) else list(command)


def _ray_start_options(compose) -> dict:
    """The ray-head's `ray start --key=value` flags, as Ray names its parameters."""
    argv = _command(compose["services"]["ray-head"])
    assert argv[:2] == ["ray", "start"]
    options = {}
    for arg in argv[2:]:
        key, sep, value = arg.removeprefix("--").partition("=")
        options[key.replace("-", "_")] = int(value) if value.isdigit() else (value if sep else True)
    return options


def _interpolated(value: str) -> str:
    """Compose's ${VAR:-default} with nothing set."""
    return re.sub(r"\$\{[A-Z_]+:-([^}]*)\}", r"\1", str(value))


def test_the_stack_is_an_api_a_ray_head_and_ray_workers_built_from_one_image(compose):
    services = compose["services"]
    assert set(services) == {"api", "ray-head", "ray-worker"}
    builds = {(s["image"], s["build"]["context"], s["build"]["dockerfile"]) for s in services.values()}
    assert len(builds) == 1
    _image, context, dockerfile = builds.pop()
    assert (ROOT / context / dockerfile).is_file()


def test_every_service_has_a_health_check(compose):
    for name, service in compose["services"].items():
        test = service["healthcheck"]["test"]
        assert test[0] == "CMD" and len(test) > 1, name
        if test[1] == "python":
            compile(test[3], f"{name}-healthcheck", "exec")  # the one-liners are valid Python


def test_the_api_runs_probebake_serve_on_the_published_port_with_the_volume_as_data_dir(compose):
    api = compose["services"]["api"]
    args = _build_parser().parse_args(_command(api)[1:])
    assert _command(api)[0] == "probebake" and args.command == "serve"
    published = {int(p.split(":")[1]) for p in api["ports"]}
    assert published == {args.port}
    assert f"localhost:{args.port}/healthz" in api["healthcheck"]["test"][-1]
    mounts = {v.split(":")[1]: v.split(":")[0] for v in api["volumes"]}
    assert str(args.data_dir) in mounts and mounts[str(args.data_dir)] in compose["volumes"]
    assert api["environment"]["PROBEBAKE_DATA_DIR"] == str(args.data_dir)


def test_the_api_environment_is_valid_service_settings_that_point_at_the_ray_head(compose, monkeypatch):
    env = compose["services"]["api"]["environment"]
    fields = {f"PROBEBAKE_{name.upper()}" for name in Settings.model_fields}
    assert set(env) <= fields
    for key, value in env.items():
        monkeypatch.setenv(key, _interpolated(value))
    settings = Settings()
    assert settings.executor == "ray"
    address = urlsplit(settings.ray_address)
    options = _ray_start_options(compose)
    assert address.scheme == "ray" and address.hostname == "ray-head"
    assert address.port == options["ray_client_server_port"]


def test_the_health_route_the_api_check_uses_exists():
    from service.routes.system import router

    assert "/healthz" in {route.path for route in router.routes}


def test_ray_workers_join_the_head_with_probebake_worker(compose):
    worker = compose["services"]["ray-worker"]
    argv = _command(worker)
    args = _build_parser().parse_args(argv[1:])
    assert argv[0] == "probebake" and args.command == "worker"
    host, port = args.address.split(":")
    options = _ray_start_options(compose)
    assert options["head"] is True and options["block"] is True
    assert host == "ray-head" and int(port) == options["port"]
    assert worker["depends_on"]["ray-head"]["condition"] == "service_healthy"
    assert worker["deploy"]["replicas"] >= 1


def test_the_worker_command_reaches_the_ray_executor():
    from worker.executors.ray_executor import run_worker

    assert callable(run_worker)


def test_the_dockerfile_copies_every_package_and_installs_extras_that_exist():
    dockerfile = (ROOT / "Dockerfile").read_text()
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    packages = [p.rstrip("*") for p in project["tool"]["setuptools"]["packages"]["find"]["include"]]
    copied = set(re.findall(r"^COPY (\S+) ", dockerfile, flags=re.MULTILINE))
    assert set(packages) <= copied
    extras = re.search(r'pip install "\.\[([a-z,]+)\]"', dockerfile)[1].split(",")
    assert set(extras) <= set(project["project"]["optional-dependencies"])
    assert "ray" in extras and "service" in extras
    cmd = re.search(r"^CMD (\[.*\])$", dockerfile, flags=re.MULTILINE)[1]
    assert _build_parser().parse_args(yaml.safe_load(cmd)[1:]).command == "serve"


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_rays_own_parser_accepts_the_head_command(compose):
    scripts = pytest.importorskip("ray.scripts.scripts", reason="the ray extra is not installed")
    argv = _command(compose["services"]["ray-head"])
    params = scripts.start.make_context("start", argv[2:]).params  # unknown options raise
    assert {k: v for k, v in params.items() if k in _ray_start_options(compose)} == _ray_start_options(compose)

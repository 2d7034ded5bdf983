"""The Docker files cannot be built here (no engine): check what can be checked without building."""

import re
import tomllib
from pathlib import Path

import pytest
import yaml

from cofact_server.serving.cli import parser as serve_parser
from cofact_server.serving.config import API_KEY_ENV, CKPT_ENV

ROOT = Path(__file__).resolve().parents[1]
DOCKERFILES = ["docker/server.Dockerfile", "docker/client.Dockerfile"]


def instructions(path):
    text = (ROOT / path).read_text().replace("\\\n", " ")
    return [(m.group(1).upper(), m.group(2).strip()) for m in re.finditer(r"^\s*([A-Za-z]+)\s+(.*)$", text, re.M)
            if not m.group(0).lstrip().startswith("#")]


def console_scripts():
    """The commands of the project's distributions (the root, the thin client, the simulators)."""
    return {name: target for folder in (".", "client", "sim_clients")
            for name, target in tomllib.loads((ROOT / folder / "pyproject.toml").read_text())["project"]
            .get("scripts", {}).items()}


@pytest.mark.parametrize("path", DOCKERFILES)
def test_every_copied_path_exists(path):
    copies = [args.split()[:-1] for op, args in instructions(path) if op == "COPY"]
    assert copies
    for sources in copies:
        for src in sources:
            assert (ROOT / src).exists(), f"{path}: COPY {src} does not exist"


@pytest.mark.parametrize("path", DOCKERFILES)
def test_entrypoint_is_a_console_script(path):
    (entry,) = [json_args for op, json_args in instructions(path) if op == "ENTRYPOINT"]
    program = yaml.safe_load(entry)[0]
    assert program in console_scripts()


def test_server_image_ports_and_health_match_the_cli_defaults():
    ops = instructions("docker/server.Dockerfile")
    defaults = serve_parser().parse_args([])
    exposed = {int(p) for op, args in ops if op == "EXPOSE" for p in args.split()}
    assert exposed == {defaults.port, defaults.grpc_port}
    entry = yaml.safe_load(next(a for op, a in ops if op == "ENTRYPOINT"))
    assert entry[entry.index("--port") + 1] == str(defaults.port)
    assert entry[entry.index("--grpc-port") + 1] == str(defaults.grpc_port)
    (health,) = [a for op, a in ops if op == "HEALTHCHECK"]
    assert f"127.0.0.1:{defaults.port}/readyz" in health  # a model still loading is not healthy


def test_server_image_refuses_to_start_without_a_checkpoint(capsys, monkeypatch):
    from cofact_server.serving import cli

    entry = yaml.safe_load(next(a for op, a in instructions("docker/server.Dockerfile") if op == "ENTRYPOINT"))
    env = " ".join(a for op, a in instructions("docker/server.Dockerfile") if op == "ENV")
    assert CKPT_ENV not in env and "HF_HUB_OFFLINE" not in env  # the user chooses both
    monkeypatch.delenv(CKPT_ENV, raising=False)
    with pytest.raises(SystemExit) as exit_info:
        cli.main(entry[1:])  # the image's own arguments, nothing else
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and err.count("\n") == 1 and f"set {CKPT_ENV}" in err
    monkeypatch.setenv(CKPT_ENV, "tiny")  # the variable the compose file sets is the one the CLI reads
    assert cli.parser().parse_args(entry[1:]).ckpt == "tiny"


def test_client_image_renders_headless():
    env = " ".join(a for op, a in instructions("docker/client.Dockerfile") if op == "ENV")
    assert "MUJOCO_GL=egl" in env


def test_compose_wires_clients_to_the_server():
    compose = yaml.safe_load((ROOT / "docker/compose.yaml").read_text())
    server, client = compose["services"]["server"], compose["services"]["libero"]
    for svc in (server, client):
        assert (ROOT / "docker" / svc["build"]["context"] / svc["build"]["dockerfile"]).exists()
    defaults = serve_parser().parse_args([])
    assert {p.split(":")[1] for p in server["ports"]} == {str(defaults.port), str(defaults.grpc_port)}
    assert API_KEY_ENV in server["environment"]  # the variable cofact-serve reads
    ckpt_mount = next(v.rsplit(":", 2)[1] for v in server["volumes"] if v.endswith(":ro"))
    assert server["environment"][CKPT_ENV] == ckpt_mount  # the checkpoint served is the one mounted
    assert ":?" in server["volumes"][0]  # compose itself refuses to start without CKPT_DIR
    cmd = client["command"]
    assert cmd[0] == "libero" and cmd[cmd.index("--host") + 1] == "server"
    assert cmd[cmd.index("--port") + 1] == str(defaults.port)
    assert client["depends_on"]["server"]["condition"] == "service_healthy"
    assert "/readyz" in " ".join(server["healthcheck"]["test"])


def test_server_image_can_compile_and_installs_the_torch_its_driver_runs():
    """Triton builds a C launcher on --compile's first call (a compiler and the Python headers); torch comes from
    the index cuda_build.py names for the image's CUDA_DRIVER, installed before the project so it is kept."""
    from cofact_server import cuda_build

    ops = instructions("docker/server.Dockerfile")
    packages = " ".join(a for op, a in ops if op == "RUN" and "apt-get install" in a).split()
    assert {"build-essential", "python3.12-dev"} <= set(packages)
    (arg,) = [a for op, a in ops if op == "ARG" and a.startswith("CUDA_DRIVER=")]
    runs = [a for op, a in ops if op == "RUN"]
    torch_step = next(i for i, a in enumerate(runs) if 'cuda_build.py --driver "$CUDA_DRIVER"' in a)
    project_step = next(i for i, a in enumerate(runs) if a.startswith("pip install ") and '".[server' in a)
    assert torch_step < project_step
    default = cuda_build.build_for_driver(arg.split("=", 1)[1])
    assert default.index is not None and default.cuda.startswith("12")  # CUDA 12: the drivers labs run
    assert not any(op == "FROM" and "nvidia/cuda" in a for op, a in ops)  # no CUDA of its own to require a driver


def test_docker_readme_documents_the_driver_each_build_needs():
    from cofact_server import cuda_build

    text = (ROOT / "docker" / "README.md").read_text()
    for threshold in (cuda_build.DRIVER_FOR_CUDA13[:1], cuda_build.DRIVER_FOR_CU128, cuda_build.DRIVER_FOR_CU126):
        assert ".".join(map(str, threshold)) in text
    for index in ("cu126", "cu128"):
        assert f"https://download.pytorch.org/whl/{index}" in text
    assert "build-essential" in text and "python3.12-dev" in text

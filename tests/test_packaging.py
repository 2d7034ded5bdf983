"""The distributions: the thin client installs alone (no torch) and runs a reach episode against a real server; the
root declares a uvicorn range the suite runs; `make test` never runs sudo or apt-get, `make install-system` does."""

import ast
import importlib.metadata
import json
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement

ROOT = Path(__file__).resolve().parents[1]
CLIENT_PACKAGES = [ROOT / "client" / "cofact_client", ROOT / "client" / "cofact"]


def _project(folder: str) -> dict:
    return tomllib.loads((ROOT / folder / "pyproject.toml").read_text())["project"]


def _requirement(folder: str, name: str, extra: str | None = None) -> Requirement:
    deps = _project(folder)["optional-dependencies"][extra] if extra else _project(folder)["dependencies"]
    return next(r for r in map(Requirement, deps) if r.name == name)


def _top_level_imports(paths: list[Path]) -> set[str]:
    """The top-level names every module under `paths` imports, anywhere in it (lazy imports included)."""
    names = set()
    for base in paths:
        for path in base.rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                    names.add(node.module.split(".")[0])
                elif isinstance(node, ast.Import):
                    names.update(a.name.split(".")[0] for a in node.names)
    return names


def test_the_client_distribution_declares_what_it_imports_and_no_torch():
    project = _project("client")
    declared = {Requirement(d).name.lower() for d in project["dependencies"]}
    assert not declared & {"torch", "lerobot", "transformers", "cofactvla"}
    assert project["scripts"]["cofact-client"] == "cofact_client.cli:main"
    # each third-party import of the client is provided by a declared distribution (names as this venv maps them)
    providers = importlib.metadata.packages_distributions()
    third_party = _top_level_imports(CLIENT_PACKAGES) - set(sys.stdlib_module_names) - {"cofact_client", "cofact"}
    undeclared = {name: providers.get(name) for name in third_party
                  if not {d.lower() for d in providers.get(name, [])} & declared}
    assert not undeclared, f"imported by cofact_client but not in client/pyproject.toml's dependencies: {undeclared}"
    # the root installs client/ and sim_clients/ beside itself (make install) and no longer packages them
    root = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert {"cofact-client", "cofact-sim"} <= {Requirement(d).name for d in root["project"]["dependencies"]}
    assert not {"client", "sim_clients"} & set(root["tool"]["setuptools"]["packages"]["find"]["where"])
    assert "cofact-client" not in root["project"]["scripts"]


# uvicorn 0.35 was the first with the sans-IO websocket protocol, but connection_guard.py also reads its partial
# frames (`frames`, 0.50), sets its close timeout (`close_timeout`, 0.53) and relies on uvicorn answering a
# keep-alive it refused with "connection: close" (0.56): the suite's connection, websocket, hardening, lockout and
# TLS tests were run on 0.56.0 (the floor; 0.53.0 failed the lockout test, 0.35.0 the first connection test) and 0.58.0.
UVICORN_FLOOR = "0.56.0"


def test_the_uvicorn_range_is_one_the_suite_runs():
    spec = _requirement(".", "uvicorn", "server").specifier
    assert spec.contains(UVICORN_FLOOR) and not spec.contains("0.55.0"), spec  # the floor is the first that works
    assert spec.contains(importlib.metadata.version("uvicorn")), "the suite is running a uvicorn outside the range"
    from uvicorn.protocols.websockets.websockets_sansio_impl import WebSocketsSansIOProtocol

    assert "self.frames" in Path(sys.modules[WebSocketsSansIOProtocol.__module__].__file__).read_text()


def _make_dry_run(*targets: str) -> str:
    if shutil.which("make") is None:
        pytest.skip("no make on this machine")
    done = subprocess.run(["make", "-n", "-B", *targets], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    return done.stdout


def test_make_test_never_runs_sudo_or_apt_get_and_make_install_system_does():
    for target in ("test", "install", "demo", "test-fast"):
        commands = _make_dry_run(target)
        assert "pytest" in commands or "pip install" in commands or "cofact_lab.demo" in commands
        assert "apt-get" not in commands and "sudo" not in commands, target
    system = _make_dry_run("install-system")
    assert "apt-get install" in system
    for package in ("libmagickwand-6.q16-6", "libusb-1.0-0"):
        assert package in system
    # CI's fresh machine gets the system libraries before the tests
    ci = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()]
    assert ci.index("make install-system") < ci.index("make test")


# ------------------------------------------------------------------ the client alone, in a fresh venv
def _clean_env(**extra: str) -> dict[str, str]:
    """The environment without this checkout on the import path, so only what pip installed is found."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    return {**env, "PIP_DISABLE_PIP_VERSION_CHECK": "1", **extra}


def _index_reachable(python: Path, tmp: Path) -> bool:
    probe = subprocess.run([str(python), "-m", "pip", "download", "--no-deps", "-q", "-d", str(tmp), "msgpack"],
                           capture_output=True, text=True, timeout=300, env=_clean_env())
    return probe.returncode == 0


@pytest.fixture(scope="module")
def client_venv(tmp_path_factory):
    """A fresh venv with only `pip install ./client ./sim_clients` (copies, so the checkout gains no build files)."""
    tmp = tmp_path_factory.mktemp("client_venv")
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    python = venv / "bin" / "python"
    if not _index_reachable(python, tmp / "probe"):
        pytest.skip("pip cannot reach a package index here: the fresh-venv install needs one")
    ignore = shutil.ignore_patterns("__pycache__", "*.egg-info", "build")
    for folder in ("client", "sim_clients"):
        shutil.copytree(ROOT / folder, tmp / "src" / folder, ignore=ignore)
    done = subprocess.run([str(python), "-m", "pip", "install", "-q", str(tmp / "src" / "client"),
                           str(tmp / "src" / "sim_clients")], capture_output=True, text=True, timeout=1200,
                          env=_clean_env())
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return venv


@pytest.mark.slow
def test_pip_install_client_gives_the_client_its_stubs_and_command_without_torch(client_venv):
    python = client_venv / "bin" / "python"
    code = ("import importlib.util, sys, cofact_client, cofact.v1.policy_pb2_grpc, cofact_client.grpc_policy, "
            "cofact_client.websocket_policy, cofact_client.runtime, cofact_client.cli as cli\n"
            "cli.build_parser(['reach', '--help'])\n"
            "print(cofact_client.__file__); print(importlib.util.find_spec('torch'))")
    done = subprocess.run([str(python), "-c", code], capture_output=True, text=True, timeout=120, env=_clean_env(),
                          cwd=client_venv)
    assert done.returncode == 0, done.stderr
    where, torch = done.stdout.split()
    assert Path(where).is_relative_to(client_venv) and torch == "None"  # installed by pip, and no torch at all
    helped = subprocess.run([str(client_venv / "bin" / "cofact-client"), "--help"], capture_output=True, text=True,
                            timeout=120, env=_clean_env(), cwd=client_venv)
    assert helped.returncode == 0 and "reach" in helped.stdout and "libero" in helped.stdout


@pytest.mark.slow
def test_the_installed_client_runs_a_reach_episode_against_a_real_server(client_venv, launch_server, tmp_path):
    server = launch_server(tmp_path, "--ckpt", "reach", "--grpc-port", "-1")
    out = tmp_path / "reach"
    try:
        done = subprocess.run([str(client_venv / "bin" / "cofact-client"), "reach", "--port", str(server.port),
                               "--episodes", "1", "--out", str(out), "--wait-s", "60"],
                              capture_output=True, text=True, timeout=300, env=_clean_env(), cwd=tmp_path)
    finally:
        server.stop()
    assert done.returncode == 0, done.stderr[-3000:]
    (record,) = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert record["status"] in ("success", "failure") and record["steps"] == 30 and record["error"] is None
    assert json.loads((out / "summary.json").read_text())["conditions"]["conflict"]["episodes"] == 1


@pytest.mark.slow
def test_a_reach_run_of_cofact_client_imports_no_torch(server, tmp_path):
    """In this environment torch is installed, so an import of it anywhere on the client's path would show."""
    done = subprocess.run([sys.executable, "-X", "importtime", "-m", "cofact_client.cli", "reach", "--port",
                           str(server.port), "--episodes", "1", "--out", str(tmp_path / "reach"), "--wait-s", "60"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    imported = {line.split("|")[-1].strip().split(".")[0] for line in done.stderr.splitlines()
                if line.startswith("import time:")}
    assert "cofact_sim" in imported and "cofact_client" in imported
    assert not imported & {"torch", "lerobot", "transformers", "cofact_server"}, imported

"""The package's seams: the method imports without the serving stack, nothing imports in a circle,
both backends keep one contract, and the server's flags come from its config."""

import ast
import dataclasses
import subprocess
import sys
import typing
from pathlib import Path

import pytest

SERVER = Path(__file__).resolve().parents[1] / "server" / "cofact_server"


@pytest.mark.slow
def test_the_method_imports_without_fastapi_uvicorn_grpc_or_ray():
    code = ("import sys, cofact_server.model.cofact_pi05, cofact_server.model.lerobot_policy, "
            "cofact_server.model.checkpoint, cofact_server.model.check, cofact_server.model.guidance\n"
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in {'fastapi', 'uvicorn', 'grpc', 'ray', "
            "'starlette', 'prometheus_client'} or m.startswith('cofact_server.serving'))\n"
            "print(','.join(bad))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", f"the method side pulled in: {out.stdout.strip()}"


def _module_imports() -> dict[str, set[str]]:
    """cofact_server module -> the cofact_server modules it imports at module level (not inside functions)."""
    graph = {}
    for path in SERVER.rglob("*.py"):
        name = "cofact_server." + ".".join(path.relative_to(SERVER).with_suffix("").parts).removesuffix(".__init__")
        deps = set()
        for node in ast.parse(path.read_text()).body:  # top-level statements only
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("cofact_server"):
                deps.add(node.module)
                deps.update(f"{node.module}.{a.name}" for a in node.names)
            elif isinstance(node, ast.Import):
                deps.update(a.name for a in node.names if a.name.startswith("cofact_server"))
        graph[name] = deps
    return {m: {d for d in deps if d in graph and d != m} for m, deps in graph.items()}


def test_no_module_of_the_server_imports_in_a_circle():
    graph = _module_imports()
    state: dict[str, int] = {}

    def visit(module: str, path: list[str]) -> None:
        state[module] = 1
        for dep in graph[module]:
            if state.get(dep) == 1:
                raise AssertionError("import cycle: " + " -> ".join(path[path.index(dep):] + [dep]))
            if dep not in state:
                visit(dep, path + [dep])
        state[module] = 2

    for module in graph:
        if module not in state:
            visit(module, [module])
    # the method side never reaches into serving
    assert not [m for m, deps in graph.items() if m.startswith("cofact_server.model")
                for d in deps if d.startswith("cofact_server.serving")]


@pytest.mark.ray
def test_both_backends_implement_the_backend_contract():
    from cofact_server.serving.backend import Backend
    from cofact_server.serving.batcher import DynamicBatcher

    members = [name for name in vars(Backend) if not name.startswith("_")]
    assert set(members) >= {"submit", "readiness", "replica_metrics", "end_session", "drain", "close", "inflight"}
    assert isinstance(DynamicBatcher(lambda obs, params: []), Backend)
    pytest.importorskip("ray")
    from cofact_server.serving.ray_serve import RayServeBackend

    missing = [name for name in members if not hasattr(RayServeBackend, name)]
    assert not missing, f"RayServeBackend lacks {missing}"


def test_every_setting_is_a_flag_and_every_flag_a_setting():
    from cofact_server.serving.cli import parser
    from cofact_server.serving.config import ServeConfig, from_args

    def leaves(cls, prefix=""):
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if f.metadata.get("internal"):
                continue
            if "group_prefix" in f.metadata:
                yield from leaves(hints[f.name], f.metadata["group_prefix"])
            else:
                yield f, prefix

    p = parser()
    flags = {a.dest for a in p._actions if a.dest != "help"}
    settings = [(prefix.replace("-", "_") + f.name) for f, prefix in leaves(ServeConfig)]
    assert sorted(flags) == sorted(settings)
    assert all(f.metadata["help"] for f, _ in leaves(ServeConfig))
    cfg = from_args(p.parse_args(["--ccr-top-k", "3", "--tls-cert", "c.pem", "--tls-key", "k.pem", "--replicas", "2",
                                  "--ray", "--mode", "cfg", "--max-message-mb", "1", "--attention", "eager"]))
    assert (cfg.ccr.top_k, cfg.tls.cert, cfg.tls.key) == (3, "c.pem", "k.pem")
    assert (cfg.ray.replicas, cfg.ray.enabled) == (2, True)
    assert cfg.defaults.mode == "cfg" and cfg.limits.max_message_bytes == 1024 * 1024
    assert cfg.engine.attention == "eager"


@pytest.mark.slow
def test_a_registered_guidance_mode_reaches_the_flags_and_the_request_checks():
    """Adding a mode is one register_mode call in guidance.py: choices, checks and metadata follow."""
    code = ("from cofact_server.model import guidance\n"
            "guidance.register_mode('half', 'half the factual velocity')(lambda c, u, g, d, e: 0.5 * c)\n"
            "from cofact_server.model.params import CofactParams\n"
            "from cofact_server.serving.cli import parser\n"
            "assert CofactParams(mode='half').mode == 'half'\n"
            "assert 'half' in next(a for a in parser()._actions if a.dest == 'mode').choices\n"
            "print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.stdout.strip() == "ok", out.stderr

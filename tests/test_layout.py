"""The package's seams: the method imports without the serving stack, no project module imports in a circle
(lazily or for types included), each room imports only its side, both backends keep one contract, the
server's flags come from its config, and docs/layout.md and docs/serve_flags.md say what the tree and the config are."""

import ast
import dataclasses
import re
import subprocess
import sys
import typing
from pathlib import Path

import pytest

SERVER = Path(__file__).resolve().parents[1] / "server" / "cofact_server"


@pytest.mark.slow
def test_the_method_imports_without_fastapi_uvicorn_grpc_or_ray():
    code = ("import sys, cofact_server.model.engine.cofact_pi05, cofact_server.model.lerobot_type.configuration_cofact_pi05, "
            "cofact_server.model.lerobot_type.modeling_cofact_pi05, cofact_server.model.lerobot_type.processor_cofact_pi05, "
            "cofact_server.model.checkpoints.loading, cofact_server.model.checkpoints.check, cofact_server.model.method.guidance\n"
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in {'fastapi', 'uvicorn', 'grpc', 'ray', "
            "'starlette', 'prometheus_client'} or m.startswith('cofact_server.serving'))\n"
            "print(','.join(bad))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", f"the method side pulled in: {out.stdout.strip()}"


ROOT = SERVER.parents[1]
PACKAGES = {"cofact_server": "server", "cofact_client": "client", "cofact_sim": "sim_clients", "cofact_lab": "lab",
            "cofact_piper": "robot_client", "cofact_robot": "robot_client"}


def _imports(tree: ast.Module) -> set[str]:
    """The modules an AST imports, anywhere in it (inside functions and type-only blocks included)."""
    deps = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            deps.add(node.module)
            deps.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            deps.update(a.name for a in node.names)
    return deps


def _module_imports() -> dict[str, set[str]]:
    """Project module -> the project modules it imports (lazy and type-only imports included)."""
    graph = {}
    for package, folder in PACKAGES.items():
        base = ROOT / folder / package
        for path in base.rglob("*.py"):
            name = ".".join((package, *path.relative_to(base).with_suffix("").parts)).removesuffix(".__init__")
            graph[name] = _imports(ast.parse(path.read_text()))
    return {m: {d for d in deps if d in graph and d != m and not m.startswith(d + ".")} for m, deps in graph.items()}


def _third_party(package: str) -> set[str]:
    base = ROOT / PACKAGES[package] / package
    return {d.split(".")[0] for path in base.rglob("*.py") for d in _imports(ast.parse(path.read_text()))}


def test_no_project_module_imports_in_a_circle_not_even_lazily():
    graph = _module_imports()
    state: dict[str, int] = {}

    def visit(module: str, path: list[str]) -> None:
        state[module] = 1
        for dep in sorted(graph[module]):
            if state.get(dep) == 1:
                raise AssertionError("import cycle: " + " -> ".join(path[path.index(dep):] + [dep]))
            if dep not in state:
                visit(dep, path + [dep])
        state[module] = 2

    for module in sorted(graph):
        if module not in state:
            visit(module, [module])


def test_each_room_imports_only_what_its_side_may():
    graph = _module_imports()

    def reaches(prefix: str, forbidden: tuple[str, ...]) -> list[str]:
        return sorted(f"{m} -> {d}" for m, deps in graph.items() if m.startswith(prefix)
                      for d in deps if d.startswith(forbidden))

    # the method side never reaches into serving
    assert not reaches("cofact_server.model", ("cofact_server.serving",))
    # the thin client, the simulators and the robot talk to a server; they never import it (nor each other)
    assert not reaches("cofact_client", ("cofact_server", "cofact_sim", "cofact_lab", "cofact_piper"))
    assert not reaches("cofact_sim", ("cofact_server", "cofact_lab", "cofact_piper"))
    assert not reaches("cofact_piper", ("cofact_server", "cofact_sim", "cofact_lab", "cofact_robot"))
    # any lerobot Robot runs on the client's robot loop without one robot's code: nothing of the PiPer's in it
    assert not reaches("cofact_robot", ("cofact_server", "cofact_sim", "cofact_lab", "cofact_piper"))
    # the thin client and the robot client import no torch and no lerobot
    for package in ("cofact_client", "cofact_piper"):
        assert not _third_party(package) & {"torch", "lerobot", "transformers"}, package


# The model's rooms, lowest first: each imports only the rooms before it (lazily included), so the math never
# depends on the engine, the engine never on lerobot's policy type, and the type never on the loader.
MODEL_LAYERS = ("method", "engine", "lerobot_type", "checkpoints")


def _model_layer(module: str) -> int | None:
    for rank, room in enumerate(MODEL_LAYERS):
        package = f"cofact_server.model.{room}"
        if module == package or module.startswith(package + "."):
            return rank
    return None


def test_the_models_rooms_import_only_the_layers_below_them():
    graph = _module_imports()
    assert {_model_layer(m) for m in graph} >= set(range(len(MODEL_LAYERS)))  # every room is found
    upward = sorted(f"{m} -> {d}" for m, deps in graph.items() if _model_layer(m) is not None
                    for d in deps if _model_layer(d) is not None and _model_layer(d) > _model_layer(m))
    assert not upward, "imports running up the layers " + " <- ".join(MODEL_LAYERS) + ":\n" + "\n".join(upward)


@pytest.mark.ray
def test_both_backends_implement_the_backend_contract():
    import inspect

    from cofact_server.serving.backend import Backend
    from cofact_server.serving.batcher import DynamicBatcher, FunctionWorker

    members = [name for name in vars(Backend) if not name.startswith("_")]
    assert isinstance(DynamicBatcher(FunctionWorker(lambda obs, params: [])), Backend)
    pytest.importorskip("ray")
    from cofact_server.serving.ray_serve import RayServeBackend

    # each implementation offers every member with the protocol's parameters, coroutine where the protocol awaits
    for impl in (DynamicBatcher, RayServeBackend):
        for name in members:
            want, got = getattr(Backend, name), getattr(impl, name, None)
            assert got is not None, f"{impl.__name__} lacks {name}"
            if isinstance(want, property):
                assert isinstance(got, property), f"{impl.__name__}.{name} is not a property"
                continue
            assert inspect.iscoroutinefunction(got) == inspect.iscoroutinefunction(want), f"{impl.__name__}.{name}"
            assert list(inspect.signature(got).parameters) == list(inspect.signature(want).parameters), \
                f"{impl.__name__}.{name}{inspect.signature(got)} differs from the protocol's {inspect.signature(want)}"


def _callers(names: set[str]) -> set[str]:
    """The serving modules that call any of `names` (as a function or a method)."""
    found = set()
    for path in (SERVER / "serving").glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call):
                f = node.func
                if (f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else None) in names:
                    found.add(path.stem)
    return found


def test_both_backends_build_and_warm_their_model_in_one_place_and_resolve_settings_in_one():
    # the in-process backend and each Ray replica start through warm_start.py; the plan is made once, by the CLI
    assert _callers({"build_worker", "warmup", "count_after_ready"}) == {"warm_start"}
    assert _callers({"start_warm_batcher"}) == {"backend_start", "ray_serve"}
    assert _callers({"resolve_plan", "plan_from_check"}) == {"cli", "plan"}
    assert _callers({"overridden", "for_max_batch", "effective_key_map", "default_key_map"}) <= {"plan", "cli"}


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
    code = ("from cofact_server.model.method import guidance\n"
            "guidance.register_mode('half', 'half the factual velocity')(lambda c, u, g, d, e: 0.5 * c)\n"
            "from cofact_server.model.params import CofactParams\n"
            "from cofact_server.serving.cli import parser\n"
            "assert CofactParams(mode='half').mode == 'half'\n"
            "assert 'half' in next(a for a in parser()._actions if a.dest == 'mode').choices\n"
            "print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.stdout.strip() == "ok", out.stderr


# ------------------------------------------------------------------ the docs that describe the tree and the flags
LAYOUT_LINE = re.compile(r"^- `([^`]+)`: (\S.*)$")  # - `path`: one sentence.


def _package_roots() -> list[Path]:
    roots = [ROOT / folder / package for package, folder in PACKAGES.items()] + [ROOT / "client" / "cofact"]
    return roots + sorted(init.parent for init in ROOT.glob("plugins/*/*/__init__.py"))


def _modules_and_packages() -> set[str]:
    """Every module file and every package (as its folder, for its __init__.py) under the project's packages."""
    found = set()
    for root in _package_roots():
        for path in root.rglob("*.py"):
            if "__pycache__" in path.parts:
                continue
            rel = path.relative_to(ROOT).as_posix()
            found.add(rel.removesuffix("__init__.py") if path.name == "__init__.py" else rel)
    return found


def test_docs_layout_has_one_line_per_module_and_lists_only_what_exists():
    lines = [m.groups() for line in (ROOT / "docs" / "layout.md").read_text().splitlines()
             if (m := LAYOUT_LINE.match(line))]
    paths = [path for path, _ in lines]
    assert len(paths) > 100, "docs/layout.md lists its modules as lines `- `path`: one sentence.`"
    assert not sorted({p for p in paths if paths.count(p) > 1}), "listed twice"
    missing = sorted(_modules_and_packages() - set(paths))
    assert not missing, "docs/layout.md has no line `- `path`: one sentence.` for:\n" + "\n".join(missing)
    gone = sorted(p for p in paths if not (ROOT / p).exists() or p.endswith("/") != (ROOT / p).is_dir())
    assert not gone, "docs/layout.md lists paths that are not in the tree:\n" + "\n".join(gone)
    long = sorted(f"{p} ({len(text)} characters)" for p, text in lines if len(text) > 160)
    assert not long, "one sentence a module (160 characters at most):\n" + "\n".join(long)


def test_the_flags_reference_is_what_serve_config_generates():
    from cofact_server.serving import flags_reference
    from cofact_server.serving.cli import parser

    committed = (ROOT / "docs" / "serve_flags.md").read_text()
    assert committed == flags_reference.markdown(), \
        "docs/serve_flags.md is stale: python -m cofact_server.serving.flags_reference docs/serve_flags.md"
    documented = set(re.findall(r"^\| `(--[a-z0-9-]+)` \|", committed, re.M))
    flags = {s for a in parser()._actions for s in a.option_strings if s.startswith("--") and s != "--help"}
    assert documented == flags
    readme = (ROOT / "README.md").read_text()
    assert "docs/serve_flags.md" in readme
    # the README links to the reference instead of listing the flags again
    assert len(set(re.findall(r"`(--[a-z0-9-]+)", readme)) & flags) <= 12

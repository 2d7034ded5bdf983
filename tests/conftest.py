import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

import logging
import subprocess
import urllib.request
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import pytest

from cofact_server.serving import launch

# Files whose tests train, start Ray or build LIBERO scenes take minutes; run first, they leave the short files
# to fill the workers' ends (`make test` spreads whole files over the cores).
LONG_MARKERS = ("train", "ray", "libero", "slow")


def pytest_collection_modifyitems(config, items):
    def rank(item):
        marks = {m.name for m in item.iter_markers()}
        return next((i for i, name in enumerate(LONG_MARKERS) if name in marks), len(LONG_MARKERS))

    def path(item):
        return item.nodeid.split("::")[0]

    file_rank: dict[str, int] = {}
    for item in items:
        file_rank[path(item)] = min(rank(item), file_rank.get(path(item), len(LONG_MARKERS)))
    items.sort(key=lambda item: file_rank[path(item)])  # stable: a file's own order is kept


def pytest_configure(config):
    try:
        import torch
    except ImportError:  # the client-only environment has no torch
        return
    torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def root_logging_restored():
    """A command's main run in the test's process (`cofact-serve --check`, ...) calls logging.basicConfig(force=True),
    which leaves a root handler on that test's captured stderr; a later test's log record would meet it closed."""
    root = logging.getLogger()
    before, level = list(root.handlers), root.level
    yield
    for handler in list(root.handlers):
        if handler not in before and type(handler) is logging.StreamHandler:
            root.removeHandler(handler)
    root.setLevel(level)


@pytest.fixture(scope="session")
def tiny_engine():
    from cofact_server.model.checkpoints.loading import load_policy
    from cofact_server.model.engine.cofact_pi05 import CofactPI05

    return CofactPI05(load_policy(device="cpu", dtype="float32"))


TASKS = ["put the red cube on the plate", "pick the blue ball", "open the top drawer",
         "move the tennis ball from the yellow plate to the blue plate"]


def random_observations(engine, n, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        obs = {key: rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for key in engine.image_keys}
        obs["observation.state"] = rng.uniform(-1, 1, engine.state_dim).astype(np.float32)
        obs["task"] = TASKS[i % len(TASKS)]
        out.append(obs)
    return out


@pytest.fixture
def observations(tiny_engine):
    return random_observations(tiny_engine, 8)


@pytest.fixture(scope="session")
def make_observations():
    return random_observations


# ------------------------------------------------------------------ cofact-serve's main in this process


class Exited(NamedTuple):
    """How a command's main ended: read as subprocess.run's result (.returncode, .stdout, .stderr) or unpacked."""

    returncode: int | str | None
    stdout: str
    stderr: str


@pytest.fixture
def serve_in_process(capsys):
    """cofact-serve's main on the CPU in this process (--check and the refusals before a server starts start
    nothing): -> its Exited. A process start costs seconds, so one real process per kind of outcome is enough."""
    from cofact_server.serving import cli

    def run(*args: str) -> Exited:
        capsys.readouterr()
        with pytest.raises(SystemExit) as exited:
            cli.main(["--device", "cpu", *args])
        out = capsys.readouterr()
        return Exited(exited.value.code, out.out, out.err)

    return run


# ------------------------------------------------------------------ a real cofact-serve on loopback


@dataclass
class RunningServer(launch.LocalServer):
    """A cofact-serve child process with its log in a file, plus HTTP helpers for tests."""

    log_path: str = ""

    def url(self, path: str) -> str:
        return f"{'https' if self.ca else 'http'}://127.0.0.1:{self.port}{path}"

    def get(self, path: str, headers: dict | None = None) -> tuple[int, str]:
        req = urllib.request.Request(self.url(path), headers=headers or {})
        try:
            with urllib.request.urlopen(req, timeout=5, context=self.ssl_context()) as r:
                return r.status, r.read().decode()
        except urllib.error.HTTPError as e:
            return e.code, e.read().decode()

    def metric(self, name: str, headers: dict | None = None) -> float:
        """Sum of all samples of a metric line prefix in /metrics."""
        _, text = self.get("/metrics", headers)
        return sum(float(line.rsplit(" ", 1)[1]) for line in text.splitlines()
                   if line.startswith(name) and not line.startswith("#"))

    def log(self) -> str:
        with open(self.log_path) as f:
            return f.read()


def start_server(tmp_path, *args, port=None, grpc_port=None, wait=True, tls=None, tls_client=None) -> RunningServer:
    """`tls`: the CA of a server started with --tls-cert (its probes then use https); `tls_client`: (cert, key)."""
    port = port or launch.free_port()
    log_path = str(tmp_path / f"serve-{port}.log")
    base = launch.start_server("--threads", "1", "--device", "cpu", *args, port=port, grpc_port=grpc_port,
                               stdout=open(log_path, "w"), stderr=subprocess.STDOUT)
    server = RunningServer(base.proc, base.port, base.grpc_port, tls, tls_client, log_path)
    if wait:
        try:
            server.wait_ready(300)
        except RuntimeError as exc:
            raise RuntimeError(f"{exc}:\n{server.log()}") from None
    return server


@pytest.fixture(scope="session")
def server(tmp_path_factory):
    s = start_server(tmp_path_factory.mktemp("server"), "--max-message-mb", "1")
    yield s
    s.stop()


LIBERO_OBJECT_TASKS = ("pick up the alphabet soup and place it in the basket",
                       "pick up the cream cheese and place it in the basket")


def write_libero_recording(root, episodes, size: int, seed: int = 0, settings: dict | None = None,
                           finalize_each: bool = False):
    """A recording in cofact-make-libero-dataset's layout, ROOT/lerobot written by lerobot's own writer, with the
    frames made up (a real one needs LIBERO scenes and minutes): EPISODES is [(task_id, episode, frames), ...];
    ROOT/attempts.jsonl lists them as kept and ROOT/cofact_libero.json holds SETTINGS (the recorder's by default).
    FINALIZE_EACH: finalised and resumed after every episode, as the recorder does (a metadata file an episode).
    Returns ROOT/lerobot."""
    import json

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from cofact_lab import libero_dataset as ld

    ds = LeRobotDataset.create(repo_id=ld.REPO_ID, root=root / "lerobot", fps=ld.FPS, features=ld.features(size, False),
                               use_videos=False)
    rng = np.random.default_rng(seed)
    for task_id, _episode, frames in episodes:
        for _ in range(frames):
            ds.add_frame({ld.IMAGE_KEY: rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
                          ld.WRIST_KEY: rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
                          "observation.state": rng.normal(size=8).astype(np.float32),
                          "action": rng.uniform(-1, 1, 7).astype(np.float32), "task": LIBERO_OBJECT_TASKS[task_id]})
        ds.save_episode()
        if finalize_each:
            ds.finalize()
            ds = LeRobotDataset.resume(ld.REPO_ID, root=root / "lerobot")
    ds.finalize()
    ld.write_global_stats(root / "lerobot")
    settings = settings or {"format": ld.FORMAT, "suite": "object", "size": size, "noise": 0.1, "seed": 7,
                            "videos": False, "fps": ld.FPS}
    (root / "cofact_libero.json").write_text(json.dumps(settings))
    (root / "attempts.jsonl").write_text("".join(
        json.dumps({"task_id": t, "episode": e, "success": True, "steps": n, "attempts": 1, "phases": [],
                    "seconds": 1.0, "frames": n}) + "\n" for t, e, n in episodes))
    return root / "lerobot"


def libero_training_batch(config, n: int, image_size: int = 32):
    """A LIBERO-shaped training batch of `n` random samples (two cameras, 8-dim state, 10 x 7 actions) through the
    small cofact_pi05 config's own processor, with the word-level tokenizer."""
    import torch

    from cofact_server.model.checkpoints.make_tiny import identity_quantile_stats
    from cofact_server.model.lerobot_type.processor_cofact_pi05 import make_processors
    from cofact_server.model.lerobot_type.word_tokenizer import build_tokenizer

    pre, _ = make_processors(config, identity_quantile_stats(), build_tokenizer(config.dimensions().vocab_size))
    g = torch.Generator().manual_seed(0)
    return pre({"observation.images.image": torch.rand(n, 3, image_size, image_size, generator=g),
                "observation.images.wrist_image": torch.rand(n, 3, image_size, image_size, generator=g),
                "observation.state": torch.rand(n, 8, generator=g) * 2 - 1,
                "action": torch.rand(n, 10, 7, generator=g) * 2 - 1,
                "task": ["pick up the butter and place it in the basket"] * n})


def libero_observation(seed=0, prompt="put the red cube on the plate"):
    rng = np.random.default_rng(seed)
    return {"observation/image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
            "observation/wrist_image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
            "observation/state": rng.uniform(-1, 1, 8).astype(np.float32),
            "prompt": prompt}


@pytest.fixture(scope="session")
def make_libero_observation():
    return libero_observation


def as_engine_observation(obs):
    """The same observation keyed the way the in-process engine takes it."""
    return {"observation.images.image": obs["observation/image"],
            "observation.images.wrist_image": obs["observation/wrist_image"],
            "observation.state": obs["observation/state"], "task": obs["prompt"]}


@pytest.fixture(scope="session")
def to_engine_observation():
    return as_engine_observation


@pytest.fixture(scope="session")
def launch_server():
    return start_server


HUB_REVISION = "0123456789abcdef0123456789abcdef01234567"


@pytest.fixture
def lay_out_hub_cache():
    """lay_out(cache, repo_id, source, revision, ref): what `hf download repo_id` leaves in HF_HUB_CACHE (blobs
    aside: the snapshot holds plain files); returns the snapshot directory."""
    import shutil

    def lay_out(cache, repo_id, source, revision=HUB_REVISION, ref="main"):
        repo_dir = cache / f"models--{repo_id.replace('/', '--')}"
        shutil.copytree(source, repo_dir / "snapshots" / revision)
        (repo_dir / "refs").mkdir(parents=True, exist_ok=True)
        (repo_dir / "refs" / ref).write_text(revision)
        return repo_dir / "snapshots" / revision

    return lay_out

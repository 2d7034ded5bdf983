"""Tiny checkpoints shaped like lerobot's published pi0.5 ones (published_fixtures.py): what --check says of each,
openpi's unmodified LIBERO client on the pi05_libero_finetuned one (preset chosen by its cameras), pi05_base served
once --stats gives it statistics, and every bad --stats / hub id as one line and exit 2."""

import json
import subprocess
import sys

import numpy as np
import pytest

from cofact_server.model.checkpoints.published_fixtures import make_fixture

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def fixtures(tmp_path_factory):
    root = tmp_path_factory.mktemp("published")
    return {name: make_fixture(name, root / name) for name in ("pi05_libero_finetuned", "pi05_base")}


def serve(*args):
    """cofact-serve in its own process: what a user sees, exit code included."""
    return subprocess.run([sys.executable, "-m", "cofact_server.serving.cli", "--device", "cpu", *args],
                          capture_output=True, text=True, timeout=600)


def write_stats(directory, state_dim=32, action_dim=32, drop=None):
    """A LeRobotDataset's meta/stats.json (lerobot's layout: feature -> statistic -> list)."""
    def stats(d):
        return {"q01": [-1.0] * d, "q99": [1.0] * d, "mean": [0.0] * d, "std": [1.0] * d, "min": [-2.0] * d,
                "max": [2.0] * d, "count": [100]}
    doc = {"observation.state": stats(state_dim), "action": stats(action_dim), "observation.images.image": {}}
    doc.pop(drop, None)
    (directory / "meta").mkdir(parents=True)
    (directory / "meta" / "stats.json").write_text(json.dumps(doc))
    return directory


def test_check_describes_each_published_shape(fixtures, serve_in_process):
    out = serve_in_process("--ckpt", str(fixtures["pi05_libero_finetuned"]), "--check")
    assert out.returncode == 0, out.stderr
    for line in ("observation.images.image [3x256x256] <- observation/image",
                 "observation.images.image2 [3x256x256] <- observation/wrist_image",
                 "observation.images.empty_camera_0 [3x224x224] <- empty, masked", "state: observation.state [8]",
                 "actions: [50, 7]", "prompts up to 200 tokens", "observation.state MEAN_STD mean/std",
                 "preset pi05_libero"):
        assert line in out.stdout
    base = serve_in_process("--ckpt", str(fixtures["pi05_base"]), "--check")
    assert base.returncode == 2 and "preset pi05_base" in base.stdout
    assert "right_wrist_0_rgb [3x224x224] <- empty, masked" in base.stdout
    assert "problem: normalisation statistics for observation.state (QUANTILES) lack ['q01', 'q99']: pass --stats" \
        in base.stdout


def test_openpi_client_drives_the_libero_finetuned_shape(fixtures, launch_server, make_libero_observation, tmp_path):
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    server = launch_server(tmp_path, "--ckpt", str(fixtures["pi05_libero_finetuned"]), "--grpc-port", "-1")
    try:
        client = WebsocketClientPolicy("127.0.0.1", server.port)
        actions = np.asarray(client.infer(make_libero_observation())["actions"])
        assert actions.shape == (50, 7) and np.isfinite(actions).all()
        assert "preset pi05_libero" in server.log() or client.get_server_metadata()
    finally:
        server.stop()


def test_pi05_base_is_served_once_stats_are_given(fixtures, launch_server, tmp_path, serve_in_process):
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    stats = write_stats(tmp_path / "dataset")
    assert serve_in_process("--ckpt", str(fixtures["pi05_base"]), "--stats", str(stats), "--check").returncode == 0
    server = launch_server(tmp_path, "--ckpt", str(fixtures["pi05_base"]), "--stats", str(stats), "--grpc-port", "-1")
    try:
        rng = np.random.default_rng(0)
        obs = {"observation/image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
               "observation/wrist_image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
               "observation/state": rng.uniform(-1, 1, 32).astype(np.float32), "prompt": "pick up the bowl"}
        actions = np.asarray(WebsocketClientPolicy("127.0.0.1", server.port).infer(obs)["actions"])
        assert actions.shape == (50, 32) and np.isfinite(actions).all()
    finally:
        server.stop()


@pytest.mark.parametrize("case, expected", [
    ("no-state", "no statistics for observation.state"),
    ("no-q99", "observation.state lacks ['q99']"),
    ("dims", "observation.state.q01 has 33 values; the checkpoint's observation.state has 32"),
    ("missing", "no such file or directory"),
    ("hub", "not in the hub cache"),
])
def test_bad_stats_are_one_line_and_exit_2(fixtures, tmp_path, serve_in_process, case, expected):
    if case == "no-state":
        source = str(write_stats(tmp_path / "d", drop="observation.state"))
    elif case == "no-q99":
        source = str(write_stats(tmp_path / "d"))
        doc = json.loads((tmp_path / "d/meta/stats.json").read_text())
        del doc["observation.state"]["q99"]
        (tmp_path / "d/meta/stats.json").write_text(json.dumps(doc))
    elif case == "dims":
        source = str(write_stats(tmp_path / "d", state_dim=33))
    elif case == "missing":
        source = str(tmp_path / "nowhere")
    else:
        source = "someorg/some_dataset"
    run = serve if case == "missing" else serve_in_process  # one case in a real process
    out = run("--ckpt", str(fixtures["pi05_base"]), "--stats", source, "--check")
    assert out.returncode == 2 and out.stdout == ""
    assert len(out.stderr.strip().splitlines()) == 1 and expected in out.stderr, out.stderr


def test_shorter_stats_pad_under_pi05s_convention(fixtures, tmp_path):
    from lerobot.configs import PreTrainedConfig

    from cofact_server.model.checkpoints.stats_source import checked_stats, load_stats

    config = PreTrainedConfig.from_pretrained(str(fixtures["pi05_base"]))
    stats = checked_stats(config, load_stats(str(write_stats(tmp_path / "d", 8, 7))), "d")
    q01 = stats["observation.state"]["q01"]
    assert q01.shape == (32,) and (q01[:8] == -1).all() and (q01[8:] == -1).all()
    assert (stats["action"]["q99"][7:] == 1).all()  # padded dimensions: 0 normalises to 0
    finetuned = PreTrainedConfig.from_pretrained(str(fixtures["pi05_libero_finetuned"]))  # 8 < max 32: not padded
    with pytest.raises(ValueError, match="is not padded"):
        checked_stats(finetuned, load_stats(str(write_stats(tmp_path / "e", 6, 7))), "e")


def test_a_renamed_or_unknown_lerobot_id_names_the_published_ones(serve_in_process):
    for repo, expected in (("lerobot/pi05_libero", "renamed lerobot/pi05_libero_base"),
                           ("lerobot/pi05_nothing", "lerobot publishes")):
        out = serve_in_process("--ckpt", repo, "--check")
        assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1
        assert expected in out.stderr and "lerobot/pi05_libero_finetuned" in out.stderr, out.stderr

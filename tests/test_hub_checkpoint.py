"""--ckpt resolution (directory, bundled name, hub repo id[@revision]), the tokenizer's, and `cofact-serve --check`;
every bad input is one line on stderr and exit code 2.

The hub cache is laid out exactly as huggingface_hub lays it (models--org--name/snapshots/REV, refs/main) and
resolved with HF_HUB_OFFLINE=1. A gated or missing repository is answered by a loopback HTTP server speaking
the hub's error protocol (HF_ENDPOINT), since the hub itself cannot be reached from here.
"""

import http.server
import json
import os
import shutil
import subprocess
import sys
import threading

import pytest

from cofact_server.model.checkpoints.loading import BUNDLED_TINY, resolve_checkpoint
from cofact_server.model.checkpoints.make_random_pi05 import full_size_config
from cofact_server.model.checkpoints.make_tiny import make_tiny_checkpoint
from cofact_server.model.lerobot_type import hub
from cofact_server.model.lerobot_type.locate import CheckpointError

pytestmark = pytest.mark.slow



@pytest.fixture
def hub_cache(tmp_path, monkeypatch):
    from huggingface_hub import constants

    cache = tmp_path / "hub"
    cache.mkdir()
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(cache))  # what HF_HUB_CACHE sets at import
    assert constants.HF_HUB_OFFLINE  # conftest sets HF_HUB_OFFLINE=1 before anything imports huggingface_hub
    return cache


def test_hub_ids_resolve_from_the_cache_offline(hub_cache, lay_out_hub_cache):
    snap = lay_out_hub_cache(hub_cache, "someorg/pi05_tiny", BUNDLED_TINY)
    assert resolve_checkpoint("someorg/pi05_tiny") == snap
    assert resolve_checkpoint(f"someorg/pi05_tiny@{snap.name}") == snap
    lay_out_hub_cache(hub_cache, "someorg/pi05_tiny", BUNDLED_TINY, revision="f" * 40, ref="v2")
    assert resolve_checkpoint("someorg/pi05_tiny@v2").name == "f" * 40


def test_local_directories_and_bundled_names_win(tmp_path, hub_cache, lay_out_hub_cache, monkeypatch):
    assert resolve_checkpoint(None) == BUNDLED_TINY and resolve_checkpoint("tiny") == BUNDLED_TINY
    local = tmp_path / "org" / "name"
    shutil.copytree(BUNDLED_TINY, local)
    monkeypatch.chdir(tmp_path)
    assert resolve_checkpoint("org/name") == local.relative_to(tmp_path)  # a directory of that name, not the hub


@pytest.mark.parametrize("spec, message", [
    ("someorg/not_cached", r"not in the hub cache .* HF_HUB_OFFLINE is set"),
    ("someorg/pi05_tiny@v9", r"not in the hub cache"),
    ("/no/such/dir", r"no such directory, not a bundled checkpoint"),
    ("a/b/c", r"no such directory"),
])
def test_unresolvable_checkpoints(hub_cache, lay_out_hub_cache, spec, message):
    lay_out_hub_cache(hub_cache, "someorg/pi05_tiny", BUNDLED_TINY)
    with pytest.raises(CheckpointError, match=message):
        resolve_checkpoint(spec)


def test_repo_id_syntax():
    assert hub.parse_repo_id("lerobot/pi05_libero") == ("lerobot/pi05_libero", None)
    assert hub.parse_repo_id("lerobot/pi05_base@refs/pr/5") == ("lerobot/pi05_base", "refs/pr/5")
    assert hub.parse_repo_id("tiny") is None and hub.parse_repo_id("/abs/path") is None


def lerobot_pi05_without_tokenizer(directory):
    """A full-size lerobot pi05 checkpoint's config and processors (no weights needed: the tokenizer is resolved
    first), naming PaliGemma's tokenizer as lerobot's own factory does, with no tokenizer/ beside it."""
    tiny = make_tiny_checkpoint(directory / "tiny")
    ckpt = directory / "pi05"
    ckpt.mkdir()
    full_size_config()._save_pretrained(ckpt)
    for f in tiny.glob("policy_*"):
        shutil.copy(f, ckpt / f.name)
    pre = json.loads((ckpt / "policy_preprocessor.json").read_text())
    for step in pre["steps"]:
        if step["registry_name"] in ("tokenizer_processor", "cofact_word_tokenizer_processor"):
            step["registry_name"] = "tokenizer_processor"  # lerobot's own step
            step["config"].pop("vocab_size", None)
            step["config"]["tokenizer_name"] = "google/paligemma-3b-pt-224"
    (ckpt / "policy_preprocessor.json").write_text(json.dumps(pre))
    return ckpt


def test_check_reports_the_bundled_checkpoint(serve_in_process):
    code, out, err = serve_in_process("--ckpt", "tiny", "--check")
    assert code == 0 and out.rstrip().endswith("ok")
    assert "observation.images.image [3x224x224] <- observation/image" in out
    assert "state: observation.state [8] <- observation/state" in out and "actions: [10, 7]" in out
    assert "normalisation statistics" in out and "(present)" in out and "tokenizer:" in out
    assert "policy type: cofact_pi05" in out


def test_check_shows_an_empty_camera(serve_in_process):
    key_map = json.dumps({"observation/image": "observation.images.image", "observation.images.wrist_image": None,
                          "observation/state": "observation.state"})
    code, out, _ = serve_in_process("--ckpt", "tiny", "--check", "--key-map", key_map)
    assert code == 0 and "observation.images.wrist_image [3x224x224] <- empty, masked" in out


def test_check_flags_missing_statistics(tmp_path, serve_in_process):
    ckpt = make_tiny_checkpoint(tmp_path / "nostats")
    (ckpt / "policy_preprocessor_step_3_normalizer_processor.safetensors").unlink()
    code, out, err = serve_in_process("--ckpt", str(ckpt), "--check")
    assert code == 2 and "problem:" in out and "normali" in out.split("problem:", 1)[1]


BAD_INPUTS = {
    "not a checkpoint": (lambda d: ["--ckpt", str(d)], "no config.json"),
    "another policy type": (lambda d: ["--ckpt", str(_act(d))], "not pi0.5"),
    "not cached offline": (lambda d: ["--ckpt", "someorg/not_cached"], "not in the hub cache"),
    "unknown feature": (lambda d: ["--key-map", '{"observation/image": "observation.images.top", '
                                   '"observation/state": "observation.state"}'], "not a feature of this checkpoint"),
    "feature left unfed": (lambda d: ["--key-map", '{"observation/image": "observation.images.image", '
                                      '"observation/state": "observation.state"}'], "fed by no wire key"),
    "not JSON": (lambda d: ["--key-map", "{observation/image:"], "nor valid JSON"),
    "gated tokenizer offline": (lambda d: ["--ckpt", str(lerobot_pi05_without_tokenizer(d))],
                                "google/paligemma-3b-pt-224"),
    "missing tokenizer dir": (lambda d: ["--tokenizer", str(d / "nope")], "no such tokenizer directory"),
    "torn normaliser statistics": (lambda d: ["--ckpt", str(_torn_normaliser(d))],
                                   "policy_preprocessor_step_3_normalizer_processor.safetensors: cannot be read"),
    "chunk_size 0 in the config": (lambda d: ["--ckpt", str(_chunk_size_0(d))],
                                   "n_action_steps (10) cannot be greater than chunk_size (0)"),
    "config.json a JSON list": (lambda d: ["--ckpt", str(_config_edited(d, lambda c: [c]))],
                                "config.json: expected a JSON object (a lerobot policy config), got a JSON list"),
    "chunk_size 1e12 in the config": (lambda d: ["--ckpt", str(_config_edited(d, lambda c: {**c, "chunk_size": 10**12}))],
                                      "chunk_size is 1000000000000; it must be a whole number in [1, 1024]"),
    "num_inference_steps 0 in the config": (
        lambda d: ["--ckpt", str(_config_edited(d, lambda c: {**c, "num_inference_steps": 0}))],
        "num_inference_steps is 0; it must be a whole number in [1, 1000]"),
    "a state of shape [0] in the config": (lambda d: ["--ckpt", str(_config_edited(d, _state_shape_0))],
                                           "feature observation.state has shape [0]; it must be [n] with 1 <= n"),
}


def _config_edited(directory, edit):
    """The tiny checkpoint with config.json replaced by edit(its content)."""
    ckpt = make_tiny_checkpoint(directory / "edited")
    config = json.loads((ckpt / "config.json").read_text())
    (ckpt / "config.json").write_text(json.dumps(edit(config)))
    return ckpt


def _state_shape_0(config):
    features = config["input_features"]
    return {**config, "input_features": {**features, "observation.state": {**features["observation.state"],
                                                                           "shape": [0]}}}


def _torn_normaliser(directory):
    """The tiny checkpoint with its normaliser's statistics cut short (a crash mid-write, a partial copy)."""
    ckpt = make_tiny_checkpoint(directory / "torn")
    stats = ckpt / "policy_preprocessor_step_3_normalizer_processor.safetensors"
    stats.write_bytes(stats.read_bytes()[:-100])
    return ckpt


def _chunk_size_0(directory):
    ckpt = make_tiny_checkpoint(directory / "chunk0")
    config = json.loads((ckpt / "config.json").read_text())
    (ckpt / "config.json").write_text(json.dumps({**config, "chunk_size": 0}))
    return ckpt


def _act(directory):
    (directory / "config.json").write_text(json.dumps({"type": "act"}))
    return directory


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
@pytest.mark.parametrize("check", [True, False], ids=["check", "serve"])
def test_bad_input_is_one_line_and_exit_2(case, check, tmp_path, serve_in_process):
    argv, message = BAD_INPUTS[case]
    code, out, err = serve_in_process(*argv(tmp_path), *(["--check"] if check else []),
                                      "--port", "0", "--grpc-port", "-1")
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("cofact-serve: ") and message in err, err
    assert "Traceback" not in err + out


class FakeHub(http.server.BaseHTTPRequestHandler):
    """The hub's answers for a gated repository and a missing one (huggingface_hub reads X-Error-Code)."""

    def do_GET(self):  # noqa: N802
        if "/gated" in self.path:
            self._error(401, "GatedRepo", "Access to model someorg/gated is restricted.")
        else:
            self._error(404, "RepoNotFound", "Repository not found")

    do_HEAD = do_GET  # noqa: N815

    def _error(self, status, code, message):
        body = json.dumps({"error": message}).encode()
        self.send_response(status)
        self.send_header("X-Error-Code", code)
        self.send_header("X-Error-Message", message)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args):
        pass


@pytest.fixture(scope="module")
def fake_hub():
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), FakeHub)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{server.server_address[1]}"
    server.shutdown()


@pytest.mark.parametrize("repo, message", [
    ("someorg/gated", "gated repository; accept its licence at https://huggingface.co/someorg/gated and log in"),
    ("someorg/missing", "no such checkpoint repository on the hub"),
])
def test_hub_errors_in_a_real_process(fake_hub, tmp_path, repo, message):
    # online (HF_HUB_OFFLINE=0) against the loopback hub, with an empty cache and no token
    env = {k: v for k, v in os.environ.items() if not k.startswith("HF_")}
    env.update(HF_ENDPOINT=fake_hub, HF_HUB_OFFLINE="0", HF_HOME=str(tmp_path / "home"),
               HF_HUB_DISABLE_TELEMETRY="1", HF_HUB_ETAG_TIMEOUT="5")
    proc = subprocess.run([sys.executable, "-m", "cofact_server.serving.cli", "--ckpt", repo, "--check"], env=env,
                          capture_output=True, text=True, timeout=240)
    assert proc.returncode == 2, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.startswith("cofact-serve:")]
    assert len(lines) == 1 and message in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("argv, message", [
    (["--ckpt", "/no/such/checkpoint"], "no such directory, not a bundled checkpoint"),
])  # one real process; the other refusals are the same code path, run in process by test_bad_input_is_one_line
def test_bad_ckpt_and_key_map_in_a_real_process(argv, message):
    proc = subprocess.run([sys.executable, "-m", "cofact_server.serving.cli", *argv, "--port", "0", "--grpc-port", "-1"],
                          capture_output=True, text=True, timeout=240)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and message in proc.stderr, proc.stderr

"""cofact-serve builds a checkpoint's model on the meta device once and reads its weights file's header once: the
pre-serve check's model and verification are handed to the load explicitly, never left in a module for it."""

import pytest

from cofact_server.model.checkpoints import loading as checkpoint
from cofact_server.model.checkpoints.check import inspect_checkpoint


@pytest.fixture
def builds_and_headers(monkeypatch):
    """(policy types built, weights files whose header was read), as they happen."""
    builds, headers = [], []
    build, header = checkpoint.build_policy, checkpoint._weights_header  # noqa: SLF001
    monkeypatch.setattr(checkpoint, "build_policy", lambda config: builds.append(config.type) or build(config))
    monkeypatch.setattr(checkpoint, "_weights_header", lambda f: headers.append(f.name) or header(f))
    return builds, headers


def test_a_load_verifies_its_weights_file_once(builds_and_headers):
    builds, headers = builds_and_headers
    loaded = checkpoint.load_policy("tiny", device="cpu", dtype="float32")
    assert builds == ["cofact_pi05"] and headers == ["model.safetensors"]
    assert not any(p.is_meta for p in loaded.policy.parameters())


def test_the_check_hands_its_model_to_the_load_and_nothing_else_does(builds_and_headers):
    builds, headers = builds_and_headers
    report = inspect_checkpoint("tiny", device="cpu", dtype="float32")  # what cofact-serve runs before serving
    assert not report.problems and builds == ["cofact_pi05"] and headers == ["model.safetensors"]
    assert not hasattr(checkpoint, "_checked")  # no module state between the check and the load
    loaded = checkpoint.load_policy(str(report.path), device="cpu", dtype="float32", verified=report.model)
    assert loaded.policy is report.model.policy  # the check's model, filled
    assert builds == ["cofact_pi05"] and headers == ["model.safetensors"]  # neither built nor verified again
    assert not any(p.is_meta for p in loaded.policy.parameters())
    other = checkpoint.load_policy(str(report.path), device="cpu", dtype="float32")  # not handed it: its own
    assert other.policy is not loaded.policy and len(builds) == len(headers) == 2


def test_a_checked_model_of_another_dtype_is_refused():
    report = inspect_checkpoint("tiny", device="cpu", dtype="float32")
    with pytest.raises(ValueError, match="in float32, not of .* in bfloat16"):
        checkpoint.load_policy(str(report.path), device="cpu", dtype="bfloat16", verified=report.model)

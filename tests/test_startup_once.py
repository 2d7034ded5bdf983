"""cofact-serve builds a checkpoint's model on the meta device once: the pre-serve check's build is the one the load
assigns the weights into."""

from cofact_server.model.checkpoints import loading as checkpoint
from cofact_server.model.checkpoints.check import inspect_checkpoint


def test_the_pre_serve_check_and_the_load_build_the_model_once(monkeypatch):
    builds = []
    real = checkpoint.build_policy
    monkeypatch.setattr(checkpoint, "build_policy", lambda config: builds.append(config.type) or real(config))
    report = inspect_checkpoint("tiny", device="cpu", dtype="float32")  # what cofact-serve runs before serving
    assert not report.problems and builds == ["cofact_pi05"]
    loaded = checkpoint.load_policy(str(report.path), device="cpu", dtype="float32")
    assert builds == ["cofact_pi05"]
    assert not any(p.is_meta for p in loaded.policy.parameters())
    checkpoint.load_policy(str(report.path), device="cpu", dtype="float32")  # a second load builds its own
    assert builds == ["cofact_pi05", "cofact_pi05"]
    inspect_checkpoint("tiny", device="cpu", dtype="float32")
    checkpoint.load_policy(str(report.path), device="cpu", dtype="bfloat16")  # another dtype: not that model
    assert len(builds) == 4

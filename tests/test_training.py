"""Training CofactVLA: the lerobot plugin, the training forward (CCR, language dropout), and
cofact-train-reach end to end (lerobot-train -> checkpoint -> cofact-serve -> cofact-client reach)."""

import json
import subprocess
import sys
from contextlib import contextmanager

import pytest
import torch

pytestmark = pytest.mark.train


def reach_batch(policy, preprocessor, n=4, seed=0, tasks=None):
    g = torch.Generator().manual_seed(seed)
    s = policy.config.image_resolution[0]
    batch = {"observation.image": torch.rand(n, 3, s, s, generator=g),
             "observation.state": torch.rand(n, 2, generator=g),
             "action": torch.rand(n, policy.config.chunk_size, 2, generator=g) * 0.1,
             "task": tasks or ["move to the red one", "move to the blue one", "move to the green one",
                               "move to the yellow one"][:n]}
    return preprocessor(batch)


@pytest.fixture(scope="module")
def small_policy():
    """A randomly initialised cofact_pi05 at the reach world's dimensions, built by lerobot's factories."""
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.factory import get_policy_class, make_policy_config, make_pre_post_processors
    from lerobot.utils.import_utils import register_third_party_plugins

    from cofact_lab.reach_train import REACH_DIMENSIONS

    register_third_party_plugins()
    cfg = make_policy_config("cofact_pi05", model_dimensions=REACH_DIMENSIONS, device="cpu", chunk_size=10,
                             n_action_steps=10, max_action_dim=2, max_state_dim=2, tokenizer_max_length=32,
                             image_resolution=(32, 32),
                             input_features={"observation.image": PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
                                             "observation.state": PolicyFeature(FeatureType.STATE, (2,))},
                             output_features={"action": PolicyFeature(FeatureType.ACTION, (2,))})
    ones = torch.ones(2)
    stats = {k: {"q01": -ones, "q99": ones, "min": -ones, "max": ones, "mean": 0 * ones, "std": ones}
             for k in ("observation.state", "action")}
    pre, post = make_pre_post_processors(cfg, dataset_stats=stats)  # resolves make_cofact_pi05_pre_post_processors
    torch.manual_seed(0)
    policy = get_policy_class("cofact_pi05")(cfg)
    return policy, pre


def test_lerobot_finds_the_plugin_distribution():
    import importlib.metadata

    from lerobot.policies.factory import get_policy_class

    from cofact_server.model.lerobot_type.modeling_cofact_pi05 import CofactPI05Policy

    assert importlib.metadata.distribution("lerobot_policy_cofact").metadata["Name"] == "lerobot_policy_cofact"
    # a fresh interpreter: only lerobot's own plugin discovery imports the module that registers the type
    code = ("from lerobot.utils.import_utils import register_third_party_plugins; register_third_party_plugins(); "
            "from lerobot.policies.factory import get_policy_class; print(get_policy_class('cofact_pi05').__name__)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "CofactPI05Policy", out.stderr[-2000:]
    assert get_policy_class("cofact_pi05") is CofactPI05Policy


def ccr_loss_inputs(policy, pre):
    """The arguments of CofactPI05Policy._ccr_loss for one reach batch, with fixed noise and times."""
    from cofact_server.model.method.prompt_mask import task_token_mask

    batch = reach_batch(policy, pre)
    images, img_masks = policy._preprocess_images(batch)
    tokens, masks = batch["observation.language.tokens"], batch["observation.language.attention_mask"]
    task_masks = task_token_mask(policy.tokenizer, list(batch["task"]), tokens.shape[1], expected_ids=tokens)
    actions = policy.prepare_action(batch)
    noise = torch.randn(actions.shape, generator=torch.Generator().manual_seed(1))
    time = torch.tensor([0.1, 0.4, 0.7, 0.95])
    return images, img_masks, tokens, masks, task_masks, actions, noise, time


@contextmanager
def config_fields(policy, **values):
    saved = {k: getattr(policy.config, k) for k in values}
    for k, v in values.items():
        setattr(policy.config, k, v)
    try:
        yield
    finally:
        for k, v in saved.items():
            setattr(policy.config, k, v)


@pytest.mark.parametrize("placement", ["forward", "cache"])
def test_two_pass_ccr_loss_at_beta_zero_equals_lerobots_joint_forward(small_policy, placement):
    """The CCR training path (prefix + cache, then the expert) computes lerobot's own loss when beta = 0."""
    policy, pre = small_policy
    inputs = ccr_loss_inputs(policy, pre)
    images, img_masks, tokens, masks, _, actions, noise, time = inputs
    policy.eval()
    joint = policy.model.forward(images, img_masks, tokens, masks, actions, noise, time)
    with config_fields(policy, ccr_placement=placement, ccr_layers=[1, 3]):
        with config_fields(policy, cofact_beta=0.0):
            split = policy._ccr_loss(*inputs)
        cleaned = policy._ccr_loss(*inputs)
    torch.testing.assert_close(split, joint, atol=2e-5, rtol=1e-4)
    assert (cleaned - joint).abs().max() > 1e-6  # beta 0.15 changes what the expert sees


def test_ccr_placement_in_the_training_forward(small_policy):
    """forward and cache placements train the same loss when only the last layer is cleaned, and differ when an
    earlier one is (later layers then see the cleaning); the forward placement backpropagates."""
    policy, pre = small_policy
    inputs = ccr_loss_inputs(policy, pre)
    policy.eval()

    def loss(placement, layers):
        with config_fields(policy, ccr_placement=placement, ccr_layers=layers):
            return policy._ccr_loss(*inputs)

    assert torch.equal(loss("forward", [3]), loss("cache", [3]))
    assert (loss("forward", [1, 3]) - loss("cache", [1, 3])).abs().max() > 1e-6
    policy.train()
    policy.zero_grad()
    loss("forward", [1, 3]).mean().backward()
    grads = {name: p.grad for name, p in policy.named_parameters() if p.grad is not None}
    assert all(torch.isfinite(g).all() for g in grads.values())
    # the K/V projections of the cleaned layer learn through the cleaning
    assert any("layers.1.self_attn.k_proj" in n and g.abs().sum() > 0 for n, g in grads.items())
    policy.zero_grad()


@pytest.mark.parametrize("field, value", [("ccr_placement", "sideways"), ("ccr_eps_mode", "percent"),
                                          ("ccr_top_k", 0), ("ccr_eps", -1.0), ("ccr_solver", "power-iteration")])
def test_a_bad_ccr_field_is_named_when_the_config_is_made(field, value):
    from cofact_server.model.lerobot_type.configuration_cofact_pi05 import CofactPI05Config

    with pytest.raises(ValueError, match="CCR"):
        CofactPI05Config(**{field: value})


def test_training_forward_backpropagates_through_ccr_and_dropout(small_policy):
    policy, pre = small_policy
    policy.train()
    policy.zero_grad()
    torch.manual_seed(3)
    loss, info = policy.forward(reach_batch(policy, pre))
    assert torch.isfinite(loss) and 0.0 <= info["language_dropped"] <= 1.0
    loss.backward()
    grads = {name: p.grad for name, p in policy.named_parameters() if p.grad is not None}
    assert all(torch.isfinite(g).all() for g in grads.values())
    assert any("vision_tower" in n and g.abs().sum() > 0 for n, g in grads.items())
    assert any("embed_tokens" in n and g.abs().sum() > 0 for n, g in grads.items())
    policy.zero_grad()


def test_full_language_dropout_makes_the_loss_independent_of_the_task(small_policy):
    policy, pre = small_policy
    policy.train()
    saved = policy.config.language_dropout
    policy.config.language_dropout = 1.0
    try:
        losses = []
        for tasks in (["move to the red one"] * 4, ["move to the blue one"] * 4):
            torch.manual_seed(5)  # same noise, time and dropout draws
            losses.append(policy.forward(reach_batch(policy, pre, tasks=tasks))[0].item())
        policy.config.language_dropout = 0.0
        torch.manual_seed(5)
        kept = policy.forward(reach_batch(policy, pre, tasks=["move to the blue one"] * 4))[0].item()
    finally:
        policy.config.language_dropout = saved
    assert losses[0] == pytest.approx(losses[1], abs=1e-6)
    assert kept != pytest.approx(losses[1], abs=1e-6)


# The scaled-down world of the end-to-end runs (cofact-train-reach's defaults otherwise).
SMALL_RUN = ["--episodes", "16", "--log-freq", "5", "--batch-size", "16", "--image-size", "32", "--threads", "1"]


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    """A scaled-down cofact-train-reach run from scratch (40 steps), shared by the tests below."""
    run = tmp_path_factory.mktemp("reach") / "run"
    cmd = [sys.executable, "-m", "cofact_lab.reach_train", "--out", str(run), "--steps", "40", "--seed", "1", *SMALL_RUN]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return run


def test_cofact_train_reach_end_to_end(trained_run, tmp_path, launch_server):
    """A scaled-down run: the loss decreases, the checkpoint loads in cofact-serve, the client evaluates it."""
    run = trained_run
    curve = json.loads((run / "loss.json").read_text())["curve"]
    assert len(curve) >= 6
    first, last = curve[0][1], sum(v for _, v in curve[-2:]) / 2
    assert last < 0.8 * first, curve
    assert (run / "loss.png").stat().st_size > 0
    ckpt = run / "checkpoint"
    assert {"config.json", "model.safetensors", "cofact_world.json"} <= {p.name for p in ckpt.iterdir()}
    assert (ckpt / "tokenizer").is_dir() and not (run / "train").exists()
    server = launch_server(tmp_path, "--ckpt", str(ckpt))
    try:
        from cofact_client import connect

        policy = connect("127.0.0.1", server.port, "ws")
        meta = policy.metadata
        policy.close()
        assert meta["trained_on"]["world"]["image_size"] == 32 and meta["trained_on"]["steps"] == 40
        runs = []
        for out in (tmp_path / "eval", tmp_path / "again"):
            ev = subprocess.run([sys.executable, "-m", "cofact_client.cli", "reach", "--port", str(server.port),
                                 "--split", "conflict", "--episodes", "2", "--mode", "opg", "--beta", "0.15",
                                 "--out", str(out)], capture_output=True, text=True, timeout=300)
            assert ev.returncode == 0, ev.stderr[-2000:]
            records = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
            assert len(records) == 2 and all(r["status"] in ("success", "failure") for r in records)
            runs.append({r["episode"]: r["final_distance"] for r in records})
        assert runs[0] == runs[1]  # per-request seeds: the same episodes replay exactly (paired comparisons)
        assert all(r["mode"] == "opg" and r["gamma"] == 2.0 and r["beta"] == 0.15 for r in records)  # as applied
        other = subprocess.run([sys.executable, "-m", "cofact_client.cli", "reach", "--port", str(server.port),
                                "--split", "conflict", "--episodes", "2", "--mode", "none", "--out",
                                str(tmp_path / "eval")], capture_output=True, text=True, timeout=300)
        assert other.returncode == 2 and "other settings" in other.stderr and "mode='opg' (now 'none')" in other.stderr
        typo = subprocess.run([sys.executable, "-m", "cofact_client.cli", "reach", "--port", str(server.port),
                               "--mode", "opgg", "--out", str(tmp_path / "typo")], capture_output=True, text=True,
                              timeout=300)
        assert typo.returncode == 2 and "opgg" in typo.stderr and "Traceback" not in typo.stderr
    finally:
        server.stop()


def test_fine_tune_from_a_checkpoint_probes_every_save(trained_run, tmp_path):
    """--init-from continues a trained checkpoint (lerobot-train --policy.path) and --save-every probes each save."""
    from safetensors.torch import load_file

    base = trained_run / "checkpoint"
    tuned = tmp_path / "tuned"
    done = subprocess.run([sys.executable, "-m", "cofact_lab.reach_train", "--out", str(tuned), "--steps", "10",
                           "--save-every", "5", "--confounder-rate", "1.0", "--init-from", str(base),
                           "--seed", "3", "--no-cofact", *SMALL_RUN], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "fine-tuning" in done.stdout and "probe at step 5" in done.stdout and "probe at step 10" in done.stdout
    probes = json.loads((tuned / "probe.json").read_text())
    assert sorted(probes) == ["10", "5"]
    assert all(0.0 <= p["swap_changes_pick"] <= 1.0 and p["samples"] == 200 for p in probes.values())
    saved = json.loads((tuned / "saves" / "5" / "cofact_world.json").read_text())  # every save, servable as it is
    assert saved["steps"] == 5 and saved["probe"] == probes["5"] and (tuned / "saves" / "5" / "tokenizer").is_dir()
    record = json.loads((tuned / "checkpoint" / "cofact_world.json").read_text())
    assert record["init_from"]["path"] == str(base) and record["init_from"]["confounder_rate"] == 0.6
    assert record["world"]["confounder_rate"] == 1.0 and record["probe"] == probes["10"]
    before = load_file(base / "model.safetensors")
    after = load_file(tuned / "checkpoint" / "model.safetensors")
    assert before.keys() == after.keys()  # same model, continued
    assert any(not torch.equal(before[k], after[k]) for k in before)
    # --until-probe: training stops at the first save whose probe reaches the bar, and that save is the run's
    early = tmp_path / "early"
    done = subprocess.run([sys.executable, "-m", "cofact_lab.reach_train", "--out", str(early), "--steps", "40",
                           "--save-every", "5", "--until-probe", "0", "--init-from", str(base), "--no-cofact",
                           *SMALL_RUN], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "probe passed 0% at step 5: stopping" in done.stdout
    assert sorted(json.loads((early / "probe.json").read_text())) == ["5"]
    assert json.loads((early / "checkpoint" / "cofact_world.json").read_text())["steps"] == 5
    assert load_file(early / "checkpoint" / "model.safetensors").keys() == after.keys()
    # a checkpoint of another world is refused in one line, before any work
    from cofact_lab import reach_train

    with pytest.raises(SystemExit) as refused:  # in this process: the refusal comes before any work
        reach_train.main(["--out", str(tmp_path / "x"), "--steps", "5", "--init-from", str(base), "--n-colours", "2",
                          *SMALL_RUN])
    assert str(refused.value).startswith("cofact-train-reach: ") and "\n" not in str(refused.value)
    assert "trained on another world (n_colours differ)" in str(refused.value)
    assert not (tmp_path / "x" / "dataset").exists()


@pytest.mark.parametrize("ccr_on", [True, False])
def test_the_training_forward_gives_the_same_loss_in_the_compact_prefix_layout(small_policy, ccr_on):
    """The training forward (CCR + language dropout, or dropout alone) on a batch with an empty camera and short
    prompts: leaving their masked tokens out of the prefix changes neither the loss nor its gradient."""
    from lerobot.configs import FeatureType, PolicyFeature

    from cofact_server.model.engine.prefix_layout import compact_prefix_inputs

    policy, pre = small_policy
    batch = reach_batch(policy, pre)
    empty = {"observation.images.empty_camera_0": PolicyFeature(FeatureType.VISUAL, (3, 32, 32))}
    with config_fields(policy, input_features={**policy.config.input_features, **empty}, train_ccr=ccr_on,
                       cofact_beta=0.15, language_dropout=0.5, ccr_layers=[1, 3]):
        images, img_masks = policy._preprocess_images(batch)
        tokens, masks = batch["observation.language.tokens"], batch["observation.language.attention_mask"]
        small_images, _, small_tokens, _, _ = compact_prefix_inputs(images, img_masks, tokens, masks)
        assert len(small_images) == len(images) - 1 == 1 and small_tokens.shape[1] < tokens.shape[1]
        policy.train()
        results = {}
        for compact in (True, False):
            policy.compact_prefix = compact
            policy.zero_grad()
            torch.manual_seed(3)
            loss, info = policy.forward(batch)
            loss.backward()
            grad = policy.model.action_out_proj.weight.grad.clone()
            results[compact] = (loss.detach(), grad, info["language_dropped"])
        policy.compact_prefix = True
        policy.eval()
    (loss_c, grad_c, dropped_c), (loss_f, grad_f, dropped_f) = results[True], results[False]
    assert dropped_c == dropped_f > 0
    torch.testing.assert_close(loss_c, loss_f, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(grad_c, grad_f, atol=1e-5, rtol=1e-4)

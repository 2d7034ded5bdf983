"""Every bundled checkpoint loads through lerobot's own factories (what lerobot-eval, lerobot-record and lerobot-train
call: make_pre_post_processors(config, pretrained_path=...) and the policy class's from_pretrained), with the weights
of its file, and nothing it stores names a path of the machine that wrote it."""

import json
import os
import shutil

import pytest
import torch
from safetensors import safe_open

from cofact_server.model.checkpoints.loading import BUNDLED, make_portable


def lerobot_load(directory):
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()  # as lerobot's scripts do: finds lerobot_policy_cofact
    config = PreTrainedConfig.from_pretrained(str(directory))
    pre, post = make_pre_post_processors(config, pretrained_path=str(directory))
    policy = get_policy_class(config.type).from_pretrained(str(directory), config=config)
    return config, pre, post, policy


def absolute_paths(directory):
    """(file, value) for every string stored in a checkpoint's JSON files or safetensors metadata that is an
    absolute path."""
    found = []

    def walk(file, value):
        if isinstance(value, dict):
            for k, v in value.items():
                walk(file, k)
                walk(file, v)
        elif isinstance(value, list):
            for v in value:
                walk(file, v)
        elif isinstance(value, str) and len(value) > 1 and (os.path.isabs(value) or value[1:3] in (":\\", ":/")):
            found.append((file.name, value))

    for file in sorted(directory.rglob("*")):
        if file.suffix == ".json":
            walk(file, json.loads(file.read_text()))
        elif file.suffix == ".safetensors":
            with safe_open(str(file), "pt") as f:
                walk(file, f.metadata() or {})
    return found


# a prompt in each checkpoint's own words (the word-level tokenizer knows its training instructions)
PROMPTS = {"libero-object": "Task: pick up the alphabet soup and place it in the basket, State: 1 2;\nAction: "}
REACH_PROMPT = "Task: reach the red circle, State: 1 2;\nAction: "


@pytest.mark.parametrize("name", sorted(BUNDLED))
def test_bundled_checkpoint_loads_through_lerobots_factories(name):
    directory = BUNDLED[name]
    config, pre, post, policy = lerobot_load(directory)
    assert config.type == "cofact_pi05"
    with safe_open(str(directory / "model.safetensors"), "pt") as f:  # from_pretrained is silent on mismatches
        key = next(k for k in f.keys() if k.endswith("action_out_proj.weight"))
        assert torch.equal(policy.state_dict()[key if key.startswith("model.") else f"model.{key}"], f.get_tensor(key))
    tokenizer_step = next(s for s in pre.steps if hasattr(s, "input_tokenizer"))
    ids = tokenizer_step.input_tokenizer(PROMPTS.get(name, REACH_PROMPT))["input_ids"]
    assert 1 not in ids  # <unk>: the rebuilt tokenizer knows every word of the prompt
    assert absolute_paths(directory) == []


def test_a_checkpoint_naming_its_tokenizer_by_an_absolute_path_is_made_portable(tmp_path):
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors

    directory = tmp_path / "ckpt"
    shutil.copytree(BUNDLED["tiny"], directory)
    pre_file = directory / "policy_preprocessor.json"
    pre = json.loads(pre_file.read_text())
    step = next(s for s in pre["steps"] if "tokenizer" in s["registry_name"])
    step["registry_name"] = "tokenizer_processor"  # as lerobot-train writes it after a fine-tune copy
    step["config"] = {k: v for k, v in step["config"].items() if k != "vocab_size"}
    step["config"]["tokenizer_name"] = str(tmp_path / "elsewhere" / "tokenizer")
    pre_file.write_text(json.dumps(pre))
    assert absolute_paths(directory) != []
    config = PreTrainedConfig.from_pretrained(str(directory))
    with pytest.raises((OSError, ValueError)):
        make_pre_post_processors(config, pretrained_path=str(directory))
    assert make_portable(directory) is True
    assert absolute_paths(directory) == []
    _, pre_loaded, _, _ = lerobot_load(directory)
    assert make_portable(directory) is False  # already portable

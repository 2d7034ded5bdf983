"""cofact-train-libero: lerobot-train through the plugin on a dataset in the LIBERO recording's format; every save
servable, and the same command again goes on from the last save."""

import json
import subprocess
import sys

import numpy as np
import pytest

from cofact_lab import libero_dataset as ld
from conftest import write_libero_recording

pytestmark = pytest.mark.train


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Two short episodes of task 0 in the recording's format (tests/test_libero_expert.py records real ones)."""
    return write_libero_recording(tmp_path_factory.mktemp("libero_ds"), [(0, 20, 12), (0, 21, 12)], size=32)


def _train(dataset, out, steps, *extra):
    cmd = [sys.executable, "-m", "cofact_lab.libero_train", "--dataset", str(dataset), "--out", str(out),
           "--steps", str(steps), "--save-every", "2", "--log-freq", "1", "--batch-size", "4", "--patch", "8", *extra]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=900)


@pytest.fixture(scope="module")
def plain_run(dataset, tmp_path_factory):
    """A plain 2-step run (its step-2 save), shared by the tests that start from it or compare with it."""
    out = tmp_path_factory.mktemp("plain") / "run"
    done = _train(dataset, out, 2)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    return out


@pytest.mark.timeout(1500)  # two lerobot-train starts and a server check; minutes each on a loaded machine
def test_every_save_is_servable_and_a_rerun_goes_on_from_the_last_save(dataset, tmp_path):
    out = tmp_path / "run"
    first = _train(dataset, out, 2, "--augment")
    assert first.returncode == 0, first.stdout[-2000:] + first.stderr[-2000:]
    save = out / "train" / "checkpoints" / "000002" / "pretrained_model"
    check = subprocess.run([sys.executable, "-m", "cofact_server.serving.cli", "--ckpt", str(save), "--check",
                            "--threads", "1"], capture_output=True, text=True, timeout=600)
    assert check.returncode == 0, check.stdout[-2000:] + check.stderr[-2000:]
    assert "resized with padding to 32x32" in check.stdout and "[10, 7]" in check.stdout
    config = json.loads((save / "config.json").read_text())
    assert config["wire_keys"]["observation/wrist_image"] == ld.WRIST_KEY and not config["train_ccr"]

    second = _train(dataset, out, 4)
    assert second.returncode == 0, second.stdout[-2000:] + second.stderr[-2000:]
    assert "resuming" in second.stdout and "from step 2" in second.stdout
    resumed = out / "train" / "checkpoints" / "000004" / "pretrained_model"
    assert (resumed / "model.safetensors").is_file()
    # the augmentation asked for at the start is lerobot's own, and the resumed part keeps it
    assert all(json.loads((p / "train_config.json").read_text())["dataset"]["image_transforms"]["enable"]
               for p in (save, resumed))
    record = json.loads((out / "loss.json").read_text())
    assert [s for s, _ in record["curve"]] == [1, 2, 3, 4]
    assert [p["from_step"] for p in record["parts"]] == [0, 2]
    assert (out / "loss.png").is_file()


@pytest.mark.timeout(1500)
def test_a_run_started_from_a_save_starts_from_its_weights(dataset, plain_run, tmp_path):
    import shutil

    import torch
    from safetensors.torch import load_file

    save = tmp_path / "a"  # a copy: its config is edited below, and the module's plain run is shared
    shutil.copytree(plain_run / "train" / "checkpoints" / "000002" / "pretrained_model", save)
    # a learning rate of 1e-12 (lerobot's schedule divides by it): the first save holds the starting weights
    cmd = [sys.executable, "-m", "cofact_lab.libero_train", "--dataset", str(dataset), "--out", str(tmp_path / "b"),
           "--steps", "1", "--save-every", "1", "--log-freq", "1", "--batch-size", "4", "--lr", "1e-12",
           "--init-from", str(save)]
    second = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert second.returncode == 0, second.stdout[-2000:] + second.stderr[-2000:]
    start, after = (load_file(p / "model.safetensors") for p in
                    (save, tmp_path / "b" / "train" / "checkpoints" / "000001" / "pretrained_model"))
    assert start.keys() == after.keys() and all(torch.allclose(start[k], after[k], atol=1e-6) for k in start)

    config = json.loads((save / "config.json").read_text())
    config["image_resolution"] = [64, 64]
    (save / "config.json").write_text(json.dumps(config))
    wrong = subprocess.run([*cmd[:6], str(tmp_path / "c"), *cmd[7:]], capture_output=True, text=True, timeout=300)
    assert wrong.returncode != 0 and "sees 64 px images, the dataset holds 32 px" in wrong.stderr
    assert "Traceback" not in wrong.stderr


def test_a_bundled_checkpoint_is_named_as_a_start_and_its_resolution_checked(dataset, tmp_path):
    cmd = [sys.executable, "-m", "cofact_lab.libero_train", "--dataset", str(dataset), "--out", str(tmp_path / "b"),
           "--steps", "1", "--init-from", "libero-object"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    # found by its name (the bundled directory), refused for its 96 px images before lerobot-train starts
    assert done.returncode != 0 and "libero-object sees 96 px images, the dataset holds 32 px" in done.stderr
    assert "Traceback" not in done.stderr and not (tmp_path / "b").exists()
    missing = subprocess.run([*cmd[:-1], "no-such-save"], capture_output=True, text=True, timeout=300)
    assert missing.returncode != 0 and "no-such-save is not a save (no config.json)" in missing.stderr


@pytest.mark.timeout(1500)
def test_the_cofactvla_recipe_trains_through_ccr_and_language_dropout_on_the_libero_features(dataset, plain_run,
                                                                                           tmp_path):
    import torch
    from safetensors.torch import load_file

    recipe = _train(dataset, tmp_path / "recipe", 2, "--cofact")
    assert recipe.returncode == 0, recipe.stdout[-2000:] + recipe.stderr[-2000:]
    saves = {name: run / "train" / "checkpoints" / "000002" / "pretrained_model"
             for name, run in (("plain", plain_run), ("recipe", tmp_path / "recipe"))}
    config = json.loads((saves["recipe"] / "config.json").read_text())
    assert config["train_ccr"] and config["language_dropout"] == 0.1 and config["cofact_beta"] == 0.15
    assert not json.loads((saves["plain"] / "config.json").read_text())["language_dropout"]
    curve = json.loads((tmp_path / "recipe" / "loss.json").read_text())["curve"]
    assert len(curve) == 2 and all(np.isfinite(loss) for _, loss in curve)
    # the same seed, data order and start: the recipe's forward (language dropout, CCR) moves the weights apart
    a, b = (load_file(s / "model.safetensors") for s in saves.values())
    assert any(not torch.allclose(a[k], b[k]) for k in a)

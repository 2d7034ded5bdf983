"""libero_heldout_loss: the bundled LIBERO save's flow-matching loss on a recording, seeded so saves pair frame by
frame."""

import json
import shutil

import numpy as np
import pytest

from cofact_lab import libero_heldout_loss as hl
from conftest import write_libero_recording


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """Two short episodes, one a task, at the bundled save's 96 px, in the recording's format."""
    return write_libero_recording(tmp_path_factory.mktemp("heldout"), [(0, 90, 9), (1, 90, 7)], size=96)


@pytest.fixture(scope="module")
def damaged_save(tmp_path_factory):
    """The bundled libero-object save with its action output layer scaled by 3: the same model, worse."""
    from safetensors.torch import load_file, save_file

    from cofact_server.model.lerobot_type.locate import resolve_checkpoint

    out = tmp_path_factory.mktemp("damaged") / "save"
    shutil.copytree(resolve_checkpoint("libero-object"), out)
    weights = load_file(out / "model.safetensors")
    names = [k for k in weights if "action_out_proj.weight" in k]
    assert names, "the save has no action_out_proj"
    for k in names:
        weights[k] = weights[k] * 3
    save_file(weights, out / "model.safetensors")
    return out


def _run(tmp_path, *args):
    hl.main([*args, "--frames", "12", "--draws", "2", "--batch-size", "5", "--out", str(tmp_path)])
    return json.loads((tmp_path / "heldout_loss.json").read_text())


def test_the_same_save_twice_pairs_to_zero_and_a_damaged_one_loses_more(recording, damaged_save, tmp_path):
    result = _run(tmp_path, "--dataset", f"rec={recording}", "--ckpt", "a=libero-object", "--ckpt", "b=libero-object",
                  "--ckpt", f"damaged={damaged_save}")
    a, b, damaged = (result["loss"][k]["rec"] for k in ("a", "b", "damaged"))
    assert a["frames"] == 12 and a["mean"] > 0 and np.isfinite(a["mean"])
    assert a["mean"] == b["mean"]  # the same noise and flow times on the same frames
    assert result["paired"]["b - a on rec"]["mean"] == 0.0
    worse = result["paired"]["damaged - a on rec"]
    assert worse["mean"] > 3 * worse["se"] > 0
    assert sum(t["frames"] for t in a["per_task"].values()) == 12 and set(a["per_task"]) == {"0", "1"}
    assert (tmp_path / "heldout_loss.png").stat().st_size > 0


def test_frames_are_spread_over_the_recording_and_capped_by_it():
    assert hl.frame_indices(100, 5) == [0, 25, 50, 74, 99]
    assert hl.frame_indices(3, 10) == [0, 1, 2]


@pytest.mark.parametrize("args, named", [
    (["--dataset", "nodir", "--ckpt", "a=libero-object"], "NAME=PATH"),
    (["--dataset", "x=/no/such/place", "--ckpt", "a=libero-object"], "meta/info.json"),
])
def test_bad_arguments_are_refused_in_one_line(args, named, tmp_path):
    with pytest.raises(SystemExit) as exc:
        hl.main([*args, "--out", str(tmp_path)])
    assert named in str(exc.value) and "\n" not in str(exc.value)


def test_a_checkpoint_that_is_not_there_is_refused_in_one_line(recording, tmp_path):
    with pytest.raises(SystemExit) as exc:
        hl.main(["--dataset", f"rec={recording}", "--ckpt", f"gone={tmp_path / 'nothing'}", "--out", str(tmp_path)])
    assert "gone=" in str(exc.value) and "\n" not in str(exc.value)

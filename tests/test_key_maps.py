"""Key maps (presets, JSON, empty cameras) and an empty camera fed and masked exactly as lerobot's pi0.5 does."""

import json

import numpy as np
import pytest
import torch

from cofact_server.model.checkpoints.key_maps import (
    PRESETS,
    KeyMapError,
    default_key_map,
    parse_key_map,
    preset_for,
    split_key_map,
)
from cofact_server.model.params import CofactParams
from cofact_server.serving.schema import InputSpec, RequestError, parse_request

PI05_BASE = ["observation.images.base_0_rgb", "observation.images.left_wrist_0_rgb",
             "observation.images.right_wrist_0_rgb"]
PI05_LIBERO = ["observation.images.image", "observation.images.image2", "observation.images.empty_camera_0"]


def test_presets_by_name_and_by_the_checkpoints_cameras():
    assert parse_key_map("pi05_base") == PRESETS["pi05_base"]
    assert preset_for(PI05_BASE) == "pi05_base" and preset_for(PI05_LIBERO) == "pi05_libero"
    images, empty, state = split_key_map(default_key_map(PI05_BASE), PI05_BASE)
    assert images == {"observation/image": PI05_BASE[0], "observation/wrist_image": PI05_BASE[1]}
    assert empty == (PI05_BASE[2],) and state == ("observation/state", "observation.state")
    images, empty, _ = split_key_map(default_key_map(PI05_LIBERO), PI05_LIBERO)
    assert set(images.values()) == set(PI05_LIBERO[:2]) and empty == (PI05_LIBERO[2],)  # lerobot's empty camera


def test_unknown_checkpoints_get_libero_keys_in_order():
    features = ["observation.images.top", "observation.images.side", "observation.images.wrist"]
    images, empty, _ = split_key_map(default_key_map(features), features)
    assert images == {"observation/image": features[0], "observation/wrist_image": features[1],
                      "observation/image_2": features[2]} and empty == ()


def test_custom_json_string_and_file(tmp_path):
    mapping = {"cam/top": PI05_BASE[0], "cam/wrist": PI05_BASE[1], PI05_BASE[2]: None, "q": "observation.state"}
    assert parse_key_map(json.dumps(mapping)) == mapping
    path = tmp_path / "map.json"
    path.write_text(json.dumps(mapping))
    assert parse_key_map(str(path)) == mapping
    spec = InputSpec.for_checkpoint(PI05_BASE, 8, mapping)
    assert spec.empty_images == (PI05_BASE[2],) and spec.wire_keys == {"cam/top": PI05_BASE[0],
                                                                       "cam/wrist": PI05_BASE[1], "q": "observation.state"}


@pytest.mark.parametrize("spec, message", [
    ("{not json", "neither a preset"),
    ("pi05_nonexistent", "neither a preset"),
    ('["a", "b"]', "expected a JSON object"),
    ('{"observation/image": 3}', "expected a JSON object"),
])
def test_malformed_key_maps(spec, message):
    with pytest.raises(KeyMapError, match=message):
        parse_key_map(spec)


@pytest.mark.parametrize("mapping, message", [
    ({"observation/image": "observation.images.nope", "observation/state": "observation.state"}, "not a feature"),
    ({"observation/image": PI05_BASE[0], "observation/state": "observation.state"}, r"fed by no wire key.*null"),
    ({"a": PI05_BASE[0], "b": PI05_BASE[0], PI05_BASE[1]: None, PI05_BASE[2]: None, "s": "observation.state"},
     "fed by two"),
    ({"observation/state": None}, "only an image feature can be left empty"),
    ({PI05_BASE[0]: None, PI05_BASE[1]: None, PI05_BASE[2]: None, "s": "observation.state"}, "every camera is empty"),
    ({"a": PI05_BASE[0], "b": PI05_BASE[1], "c": PI05_BASE[2]}, "observation.state"),
])
def test_key_maps_that_do_not_fit_the_checkpoint(mapping, message):
    with pytest.raises(KeyMapError, match=message):
        split_key_map(mapping, PI05_BASE)


def test_an_empty_camera_is_not_required_on_the_wire(make_libero_observation):
    spec = InputSpec.for_checkpoint(PI05_BASE, 8, PRESETS["pi05_base"])
    obs, _ = parse_request(spec, make_libero_observation(), CofactParams())
    assert set(obs) == {PI05_BASE[0], PI05_BASE[1], "observation.state", "task"}
    missing = make_libero_observation()
    del missing["observation/wrist_image"]
    with pytest.raises(RequestError, match="observation/wrist_image: missing"):
        parse_request(spec, missing, CofactParams())


def test_empty_camera_is_fed_and_masked_exactly_as_lerobot_does(tiny_engine, make_libero_observation,
                                                                  to_engine_observation):
    from cofact_server.model.engine.cofact_pi05 import CofactPI05

    eng = CofactPI05(tiny_engine.loaded, ccr_settings=tiny_engine.ccr, compact_prefix=False)  # lerobot's layout
    wrist = "observation.images.wrist_image"
    spec = InputSpec.for_checkpoint(eng.image_keys, eng.state_dim,
                                    {"observation/image": "observation.images.image", wrist: None,
                                     "observation/state": "observation.state"})
    obs, _ = parse_request(spec, make_libero_observation(seed=4), CofactParams())
    batch = eng.prepare([obs])
    # lerobot's own path for a batch without that camera: its preprocessor, then PI05Policy._preprocess_images
    full = to_engine_observation(make_libero_observation(seed=4))
    processed = eng.loaded.preprocessor({"observation.images.image": torch.as_tensor(
        full["observation.images.image"]).permute(2, 0, 1)[None].float() / 255,
        "observation.state": torch.as_tensor(full["observation.state"])[None], "task": [full["task"]]})
    images, masks = eng.policy._preprocess_images(processed)
    assert [m.tolist() for m in batch.image_masks] == [m.tolist() for m in masks] == [[True], [False]]
    assert torch.equal(batch.images[1], images[1]) and bool((batch.images[1] == -1).all())
    params = [CofactParams("none", 0.0, 0.0, seed=3)]
    noise = eng.noise_for(params)
    stock = eng.model.sample_actions(images, masks, processed["observation.language.tokens"],
                                     processed["observation.language.attention_mask"], noise=noise)
    torch.testing.assert_close(eng.sample_actions(batch, params), stock, atol=1e-5, rtol=1e-5)
    # masked means ignored: any image in that slot gives the same actions, while a black image that is fed does not
    fed_black = eng.prepare([{**obs, wrist: np.zeros((224, 224, 3), np.uint8)}])
    moved = eng.sample_actions(fed_black, params)
    assert (moved - stock).abs().max() > 1e-4
    batch.images[1] = torch.rand_like(batch.images[1])
    torch.testing.assert_close(eng.sample_actions(batch, params), stock, atol=1e-5, rtol=1e-5)
    # the compact prefix (the default) leaves that camera out altogether, and the actions stay lerobot's
    compact = tiny_engine.prepare([obs])
    assert len(compact.images) == 1
    torch.testing.assert_close(tiny_engine.sample_actions(compact, params), stock, atol=1e-5, rtol=1e-5)


def test_metadata_lists_the_empty_cameras(tiny_engine):
    from cofact_server.serving.worker import PolicyWorker

    spec = InputSpec.for_checkpoint(tiny_engine.image_keys, tiny_engine.state_dim,
                                    {"observation/image": "observation.images.image",
                                     "observation.images.wrist_image": None, "observation/state": "observation.state"})
    meta = PolicyWorker(tiny_engine, spec, CofactParams()).metadata()
    assert meta.empty_images == ("observation.images.wrist_image",)
    assert "observation/wrist_image" not in meta.to_wire()["observation_keys"]

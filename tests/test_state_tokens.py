"""--state-tokens ordinal: a small pi0.5 built from scratch starts the state's bin-number tokens ordered (the ids the
processor writes the state with), a save's own weights replace the start when it is loaded, and the option is
refused where it cannot apply."""

import numpy as np
import pytest
import torch

from cofact_lab.libero_train import main as train_main
from cofact_lab.libero_train import model_dimensions
from cofact_server.model.checkpoints.loading import load_policy, save_checkpoint
from cofact_server.model.checkpoints.make_tiny import identity_quantile_stats, tiny_config
from cofact_server.model.lerobot_type.configuration_cofact_pi05 import CofactPI05Config
from cofact_server.model.lerobot_type.modeling_cofact_pi05 import CofactPI05Policy
from cofact_server.model.lerobot_type.processor_cofact_pi05 import make_processors
from cofact_server.model.lerobot_type.state_tokens import N_BINS, number_token_ids, ordinal_code
from cofact_server.model.lerobot_type.word_tokenizer import build_tokenizer

torch.set_num_threads(1)


def _policy(init, seed=0):
    config = tiny_config(image_size=32)
    config.model_dimensions = model_dimensions(16, 128)
    config.tokenizer_max_length = 40
    config.state_token_init = init
    torch.manual_seed(seed)
    return CofactPI05Policy(config)


def _bin_rows(policy):
    table = policy.model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight.detach()
    return table[number_token_ids(policy.tokenizer)]


def _similarity(rows, apart):
    n = torch.nn.functional.normalize(rows, dim=1)
    return (n[:-apart] * n[apart:]).sum(1).mean().item()


def test_the_ordinal_code_orders_the_bins_at_the_norm_asked():
    code = ordinal_code(N_BINS, 128, norm=0.3)
    assert torch.allclose(code.norm(dim=1), torch.full((N_BINS,), 0.3), atol=1e-5)
    sims = [_similarity(code, d) for d in (1, 4, 16, 64)]
    assert sims == sorted(sims, reverse=True) and sims[0] > 0.9 and abs(_similarity(code, 128)) < 0.2
    with pytest.raises(ValueError, match="even width"):
        ordinal_code(N_BINS, 127, norm=1.0)


def test_a_model_from_scratch_starts_the_state_tokens_the_processor_writes_ordered():
    ordinal, random = _policy("ordinal"), _policy("random")
    assert _similarity(_bin_rows(ordinal), 1) > 0.9 > 0.2 > abs(_similarity(_bin_rows(random), 1))
    table = ordinal.model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight
    assert _bin_rows(ordinal).norm(dim=1).mean() == pytest.approx(table.norm(dim=1).mean().item(), rel=0.1)
    # the ids initialised are the ones the prompt's state is written with: bin k is the token "k"
    dims = ordinal.config.dimensions()
    pre, _ = make_processors(ordinal.config, identity_quantile_stats(), build_tokenizer(dims.vocab_size))
    state = torch.tensor([[-1.0, -0.5, 0.0, 0.5, 0.99, 0.1, -0.1, 0.25]])
    batch = pre({"observation.images.image": torch.rand(1, 3, 32, 32),
                 "observation.images.wrist_image": torch.rand(1, 3, 32, 32),
                 "observation.state": state, "task": ["pick up the butter and place it in the basket"]})
    tokens = batch["observation.language.tokens"][0].tolist()
    bins = np.digitize(state.numpy()[0], np.linspace(-1, 1, N_BINS + 1)[:-1]) - 1
    ids = number_token_ids(ordinal.tokenizer)
    written = [ids[b] for b in bins]
    start = next(i for i in range(len(tokens)) if tokens[i:i + len(written)] == written)
    assert start > 0


def test_a_saved_model_loads_its_own_state_tokens_not_the_start(tmp_path):
    trained = _policy("ordinal")
    table = trained.model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight
    with torch.no_grad():
        table[number_token_ids(trained.tokenizer)] = torch.randn(N_BINS, table.shape[1])
    tokenizer = build_tokenizer(trained.config.dimensions().vocab_size)
    pre, post = make_processors(trained.config, identity_quantile_stats(), tokenizer)
    save_checkpoint(trained, pre, post, tokenizer, tmp_path)
    loaded = CofactPI05Policy.from_pretrained(tmp_path)  # lerobot's loader (lerobot-train --policy.path)
    assert loaded.config.state_token_init == "ordinal"
    assert torch.equal(_bin_rows(loaded), _bin_rows(trained))
    served = load_policy(tmp_path, device="cpu")  # cofact-serve's, which builds the model on the meta device
    assert torch.equal(_bin_rows(served.policy), _bin_rows(trained))


def test_the_option_is_refused_where_it_cannot_apply(tmp_path):
    with pytest.raises(ValueError, match="state_token_init must be one of random, ordinal"):
        CofactPI05Config(model_dimensions=model_dimensions(16, 128), state_token_init="sorted")
    with pytest.raises(ValueError, match="word-level tokenizer"):
        CofactPI05Config(state_token_init="ordinal")  # PaliGemma's tokenizer: a pretrained model's numbers
    dataset = tmp_path / "lerobot"
    (dataset / "meta").mkdir(parents=True)
    (dataset / "meta" / "info.json").write_text("{}")
    with pytest.raises(SystemExit, match="--state-tokens starts a model from scratch"):
        train_main(["--dataset", str(dataset), "--out", str(tmp_path / "run"), "--init-from", "libero-object",
                    "--state-tokens", "ordinal"])

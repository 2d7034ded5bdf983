"""The task span on subword tokenizers: every token carrying a task character is masked, nothing of the
state digits or the scaffold beyond the straddling tokens. A Gemma-style tokenizer is built offline and
loaded through the class transformers uses for PaliGemma's (GemmaTokenizerFast)."""

import pytest
import torch
from lerobot.lerobot_types import TransitionKey
from lerobot.policies.pi05.processor_pi05 import Pi05PrepareStateTokenizerProcessorStep
from lerobot.processor import TokenizerProcessorStep
from lerobot.utils.constants import OBS_LANGUAGE_TOKENS
from transformers import GemmaTokenizerFast

from cofact_server.model.lerobot_type.word_tokenizer import build_gemma_style_tokenizer, build_tokenizer, save_tokenizer
from cofact_server.model.method.prompt_mask import TASK_PREFIX, task_token_mask


@pytest.fixture(scope="module")
def gemma(tmp_path_factory):
    # saved and reloaded the way a checkpoint's tokenizer/ is: AutoTokenizer resolves it to GemmaTokenizerFast
    from transformers import AutoTokenizer

    directory = tmp_path_factory.mktemp("tok") / "tokenizer"
    save_tokenizer(build_gemma_style_tokenizer(), directory)
    tok = AutoTokenizer.from_pretrained(str(directory), local_files_only=True)
    assert isinstance(tok, GemmaTokenizerFast)
    return tok


def pi05_prompt(task: str, state=(0.1, -0.5, 0.9)) -> str:
    """The prompt exactly as lerobot's pi0.5 preprocessing writes it."""
    step = Pi05PrepareStateTokenizerProcessorStep()
    out = step({TransitionKey.OBSERVATION: {"observation.state": torch.tensor([state])},
                TransitionKey.COMPLEMENTARY_DATA: {"task": [task]}})
    return out[TransitionKey.COMPLEMENTARY_DATA]["task"][0]


def spans(tok, prompt: str, max_length: int):
    enc = tok([prompt], max_length=max_length, truncation=True, padding="max_length", padding_side="right",
              return_offsets_mapping=True)
    return enc["input_ids"][0], [tuple(o) for o in enc["offset_mapping"][0]], enc["attention_mask"][0]


def check_exact_span(tok, task: str, max_length: int = 64):
    """-> (mask, offsets, prompt) after asserting the rule token by token."""
    prompt = pi05_prompt(task)
    cleaned = task.strip()
    task_chars = set(range(len(TASK_PREFIX), len(TASK_PREFIX) + len(cleaned)))  # from the task itself, not the parser
    state_start = prompt.rindex(", State: ") + len(", State: ")  # the scaffold's, after any inside the task
    state_chars = set(range(state_start, prompt.index(";\nAction")))
    ids = TokenizerProcessorStep(tokenizer=tok, max_length=max_length, padding_side="right", padding="max_length")
    expected = ids({TransitionKey.OBSERVATION: {}, TransitionKey.COMPLEMENTARY_DATA: {"task": [prompt]}})
    expected_ids = expected[TransitionKey.OBSERVATION][OBS_LANGUAGE_TOKENS]
    mask = task_token_mask(tok, [prompt], max_length, expected_ids=expected_ids)[0]
    _, offsets, attention = spans(tok, prompt, max_length)
    for i, (start, end) in enumerate(offsets):
        chars = set(range(start, end))
        carries_task = bool(chars & task_chars) and attention[i]
        assert bool(mask[i]) == carries_task, f"token {i} {prompt[start:end]!r} at {(start, end)}"
        if mask[i]:
            assert not chars & state_chars, f"token {i} {prompt[start:end]!r} carries state digits"
    return mask, offsets, prompt


def test_leading_word_is_masked_although_its_piece_starts_at_the_space(gemma):
    mask, offsets, prompt = check_exact_span(gemma, "pick up the black bowl")
    first = next(i for i, (s, e) in enumerate(offsets) if e > len(TASK_PREFIX))
    assert offsets[first][0] == len(TASK_PREFIX) - 1  # "▁pick" starts at the scaffold's space
    assert mask[first]


def test_task_punctuation_merged_with_the_scaffold_is_masked(gemma):
    mask, offsets, prompt = check_exact_span(gemma, "open the top drawer.")
    end = len(TASK_PREFIX) + len("open the top drawer.")
    straddling = [i for i, (s, e) in enumerate(offsets) if s < end < e]
    assert straddling and prompt[slice(*offsets[straddling[0]])] == ".,"  # the tokenizer merges "." with ","
    assert mask[straddling[0]]


def test_repeated_words_digits_and_scaffold_words_inside_the_task(gemma):
    check_exact_span(gemma, "put the bowl on the bowl then the bowl")
    mask, offsets, prompt = check_exact_span(gemma, "move block 3 to State: 7, Action: 12 and stack")
    assert prompt.count(", State: ") == 1 and "State:" in prompt[: prompt.index(", State: ")]


def test_unicode_and_byte_fallback(gemma):
    mask, offsets, prompt = check_exact_span(gemma, "pon el cuenco sobre la mesa ☃ café 把碗放在盘子上")
    ids, _, _ = spans(gemma, prompt, 64)
    pieces = gemma.convert_ids_to_tokens(ids)
    assert any(p.startswith("<0x") for p in pieces)  # characters outside the vocabulary fall back to bytes


def test_truncation_at_the_tokenizer_max_length(gemma):
    mask, offsets, prompt = check_exact_span(gemma, "pick up the black bowl between the plate and the ramekin and "
                                                    "place it on the plate", max_length=12)
    assert mask.sum() == 10  # everything after <bos> and "Task:" is task, the state is cut off entirely


def test_the_containment_rule_would_leak_the_verb_and_the_punctuation(gemma):
    # the rule this replaces (start >= task start and end <= task end) on the same prompt
    prompt = pi05_prompt("open the top drawer.")
    _, offsets, _ = spans(gemma, prompt, 64)
    start, end = len(TASK_PREFIX), prompt.rindex(", State: ")
    contained = [s >= start and e <= end and e > s for s, e in offsets]
    mask = task_token_mask(gemma, [prompt], 64)[0].tolist()
    leaked = [prompt[s:e] for (s, e), c, m in zip(offsets, contained, mask) if m and not c]
    assert leaked == [" open", ".,"]


def test_word_level_tokenizer_span_is_unchanged():
    tok = build_tokenizer(512)
    mask, offsets, prompt = check_exact_span(tok, "put the red cube on the plate")
    assert [prompt[s:e] for (s, e), m in zip(offsets, mask) if m] == "put the red cube on the plate".split()
    # its pre-tokenizer also glues the task's "." to the scaffold's ",": one token (<unk>), masked
    mask, offsets, prompt = check_exact_span(tok, "open the top drawer.")
    assert [prompt[s:e] for (s, e), m in zip(offsets, mask) if m] == ["open", "the", "top", "drawer", ".,"]

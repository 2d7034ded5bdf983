"""An offline word-level tokenizer for small pi0.5 checkpoints (the PaliGemma one lives on the hub only).

It covers the pi0.5 prompt format ("Task: ..., State: <0-255 digits>;\nAction: ") and the words
of common manipulation instructions; anything else maps to <unk>. Saved as a
PreTrainedTokenizerFast, so lerobot's TokenizerProcessorStep loads it like any hub tokenizer.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

from tokenizers import Tokenizer, models, normalizers, pre_tokenizers, processors
from transformers import PreTrainedTokenizerFast

SPECIAL_TOKENS = ["<pad>", "<unk>", "<bos>", "<eos>"]
PUNCTUATION = [":", ",", ";", ".", "'", "-", "/", "(", ")", "!", "?"]
PROMPT_WORDS = ["task", "state", "action"]
INSTRUCTION_WORDS = """
a an the this that these those it its one ones and or of to into onto in on at from with without by for
up down over under above below behind front back left right middle center top bottom side near far next
between inside outside away toward towards closer farther first then after before again
pick place put move push pull open close turn lift grasp grab drop stack insert remove take bring set
go reach touch slide rotate flip pour wipe hang fold press pass hold release get leave make keep use
red green blue yellow black white orange purple pink brown gray grey cyan magenta gold silver dark light
big small large tiny little tall short long wide round square circle triangle cube cuboid block ball
box bowl plate cup mug bottle can jar basket tray shelf drawer cabinet door microwave oven stove
burner sink faucet table counter rack lid knob handle caddy book pot pan kettle spoon fork knife
apple banana orange tomato eggplant carrot potato lemon peach tennis tissue bag pen cheese butter milk
ketchup sauce soup cream chocolate pudding salad dressing wine alphabet cookies juice box bbq tomato
object objects item items thing things target goal gripper robot arm base marker star heart cross
all both each every other another same different only last second third front-most
""".split()


def vocabulary(size: int = 512) -> list[str]:
    words: list[str] = []
    for w in SPECIAL_TOKENS + PUNCTUATION + PROMPT_WORDS + [str(i) for i in range(256)] + INSTRUCTION_WORDS:
        if w not in words:
            words.append(w)
    if len(words) > size:
        raise ValueError(f"vocabulary needs {len(words)} entries, more than the size {size}")
    words += [f"<unused{i}>" for i in range(size - len(words))]
    return words


def build_tokenizer(size: int = 512, extra_words: list[str] | tuple[str, ...] = ()) -> PreTrainedTokenizerFast:
    words = vocabulary(size)
    for w in extra_words:  # replace unused slots with task words the caller needs
        w = w.lower()
        if w not in words:
            slot = next((i for i, x in enumerate(words) if x.startswith("<unused")), None)
            if slot is None:
                raise ValueError(f"no room in a {size}-word vocabulary for {w!r}")
            words[slot] = w
    tok = Tokenizer(models.WordLevel({w: i for i, w in enumerate(words)}, unk_token="<unk>"))
    tok.normalizer = normalizers.Lowercase()
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    tok.post_processor = processors.TemplateProcessing(single="<bos> $A", special_tokens=[("<bos>", 2)])
    return PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<pad>", unk_token="<unk>",
                                   bos_token="<bos>", eos_token="<eos>")


def save_tokenizer(tokenizer: PreTrainedTokenizerFast, directory: Path) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    tokenizer.save_pretrained(directory)
    # AutoTokenizer resolves the tokenizer class through the model type, as for PaliGemma's.
    (directory / "config.json").write_text(json.dumps({"model_type": "paligemma"}) + "\n")


# ---------------------------------------------------------------- a Gemma-style subword tokenizer
# PaliGemma's tokenizer (gated on the hub) is Gemma's SentencePiece BPE: pieces carry the space before a
# word ("▁pick"), unknown characters fall back to bytes (<0xC3>), and punctuation merges across word ends
# (".,"). This offline stand-in has the same structure, so the task span is tested against the real rules.
GEMMA_SPECIAL_TOKENS = ["<pad>", "<eos>", "<bos>", "<unk>", "<mask>"]
BYTE_TOKENS = [f"<0x{i:02X}>" for i in range(256)]
GEMMA_STYLE_CORPUS = [
    "Task: pick up the black bowl between the plate and the ramekin and place it on the plate, "
    "State: 12 128 255 0;\nAction: ",
    "Task: open the top drawer and put the bowl inside., State: 3 44 200 17;\nAction: ",
    "Task: put the cream cheese in the bowl., State: 101 99 7;\nAction: ",
    "Task: turn on the stove, State: 64 32 16 8 4 2 1;\nAction: ",
    "Task: push the plate to the front of the stove, State: 250 251 252 253 254;\nAction: ",
    "Task: put both the alphabet soup and the tomato sauce in the basket., State: 90 91 92;\nAction: ",
    "Task: move the red cube onto the blue plate!, State: 5 6 7 8 9 10 11;\nAction: ",
]


def build_gemma_style_tokenizer(vocab_size: int = 800, extra_text: list[str] | tuple[str, ...] = ()):
    """A small byte-fallback BPE tokenizer with Gemma's conventions, loaded through GemmaTokenizerFast
    (the class transformers uses for PaliGemma's tokenizer). Deterministic: same corpus, same vocabulary."""
    from tokenizers import decoders, trainers
    from transformers import GemmaTokenizerFast

    corpus = GEMMA_STYLE_CORPUS + [" ".join(INSTRUCTION_WORDS)] + [" ".join(map(str, range(256)))] + list(extra_text)
    tok = Tokenizer(models.BPE(unk_token="<unk>", byte_fallback=True, fuse_unk=True))
    tok.pre_tokenizer = pre_tokenizers.Metaspace(replacement="▁", prepend_scheme="never", split=True)
    tok.decoder = decoders.Sequence([decoders.Replace("▁", " "), decoders.ByteFallback(), decoders.Fuse()])
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=GEMMA_SPECIAL_TOKENS + BYTE_TOKENS,
                                  show_progress=False)
    tok.train_from_iterator(corpus * 8, trainer)  # repeated so that frequent pairs (".,", "▁the") merge
    bos = tok.token_to_id("<bos>")
    tok.post_processor = processors.TemplateProcessing(single="<bos> $A", special_tokens=[("<bos>", bos)])
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "tokenizer.json"
        tok.save(str(path))
        return GemmaTokenizerFast(tokenizer_file=str(path))

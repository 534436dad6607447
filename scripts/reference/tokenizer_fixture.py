#!/usr/bin/env python3
"""A small Qwen2-style tokenizer.json (byte-level BPE, Qwen's split regex, the InternVL special tokens)
trained on driving text, and the ids Hugging Face `tokenizers` gives for ogd's prompts, for ogd's
tokenizer and chat-template tests.

    pip install tokenizers && python3 scripts/reference/tokenizer_fixture.py
Writes tests/fixtures/tokenizer/tokenizer.json and tests/fixtures/tokenizer/expected.json.
"""
import json
import pathlib

from tokenizers import Regex, Tokenizer, decoders, models, pre_tokenizers, trainers

QWEN_SPLIT = (r"(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]+[\r\n]*|\s*[\r\n]+|\s+(?!\S)|\s+")
SPECIAL = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<img>", "</img>", "<IMG_CONTEXT>"]
CORPUS = [
    "I am driving at 8.5 m/s on a straight two-lane road; the limit here is about 11 m/s.",
    "There is a stop sign and a stop line about 23 m ahead in my lane.",
    "A pedestrian is crossing my lane about 17 m ahead. A vehicle is ahead in my lane.",
    "Observation: Reflection: Decision: go straight 12 m, speeding up, then curve gently left 17 m, slowing down; stop within 30 m.",
    "You are a driving assistant. Describe the scene and plan the next 5 seconds.",
    "FRONT FRONT_LEFT FRONT_RIGHT SIDE_LEFT SIDE_RIGHT camera image past states intent GO_STRAIGHT GO_LEFT GO_RIGHT",
] * 20

tok = Tokenizer(models.BPE())
tok.pre_tokenizer = pre_tokenizers.Sequence([
    pre_tokenizers.Split(Regex(QWEN_SPLIT), behavior="isolated"),
    pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
])
tok.decoder = decoders.ByteLevel()
trainer = trainers.BpeTrainer(vocab_size=400, special_tokens=SPECIAL, initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
tok.train_from_iterator(CORPUS, trainer)

out = pathlib.Path(__file__).resolve().parents[2] / "tests" / "fixtures" / "tokenizer"
out.mkdir(parents=True, exist_ok=True)
tok.save(str(out / "tokenizer.json"))

# Prompts exactly as ogd builds them (data/src/tokenizer.rs, `chat_prompt`), here written out by hand.
SYSTEM = "You are a driving assistant."
def image(n_tiles):
    return "<img>" + "<IMG_CONTEXT>" * (256 * n_tiles) + "</img>"
prompts = {
    "two_images": "<|im_start|>system\n" + SYSTEM + "<|im_end|>\n<|im_start|>user\n"
                  + "FRONT: " + image(1) + "\nSIDE_LEFT: " + image(2) + "\n"
                  + "Intent: GO_LEFT. Describe the scene and plan the next 5 seconds.<|im_end|>\n<|im_start|>assistant\n",
    "answer": "Observation: I am driving at 8.5 m/s; stop within 30 m.<|im_end|>\n",
}
expected = {k: tok.encode(v, add_special_tokens=False).ids for k, v in prompts.items()}
expected["special"] = {s: tok.token_to_id(s) for s in SPECIAL}
(out / "expected.json").write_text(json.dumps(expected))
print(f"vocab {tok.get_vocab_size()}, prompt lengths {[len(v) for k, v in expected.items() if k != 'special']}")

#!/usr/bin/env python3
"""Tiny random models and transformers' outputs on them, for ogd's model fidelity tests.

For each model: save_pretrained() into tests/fixtures/models/<name>/ (config.json + model.safetensors,
exactly the files a real checkpoint has), and reference.safetensors there with the inputs and
transformers' last_hidden_state (after the final norm) and logits, float32, eager attention.

    pip install torch transformers safetensors && python3 scripts/reference/tiny_models.py
"""
import pathlib

import torch
from safetensors.torch import save_file
from transformers import Qwen2Config, Qwen2ForCausalLM

ROOT = pathlib.Path(__file__).resolve().parents[2] / "tests" / "fixtures" / "models"


def qwen2(name, tied, seed):
    torch.manual_seed(seed)
    cfg = Qwen2Config(
        vocab_size=320, hidden_size=64, intermediate_size=112, num_hidden_layers=3, num_attention_heads=4,
        num_key_value_heads=2, max_position_embeddings=256, rms_norm_eps=1e-6, rope_theta=1_000_000.0,
        tie_word_embeddings=tied, attn_implementation="eager", torch_dtype="float32",
    )
    model = Qwen2ForCausalLM(cfg).eval()
    # Random biases too (transformers initialises them to zero, which would hide a missing bias).
    with torch.no_grad():
        for n, p in model.named_parameters():
            if n.endswith("bias") or "norm" in n:
                p.add_(torch.randn_like(p) * 0.1)
    out = ROOT / name
    model.save_pretrained(out, safe_serialization=True)
    input_ids = torch.randint(0, cfg.vocab_size, (2, 11), generator=torch.Generator().manual_seed(seed + 1))
    with torch.no_grad():
        r = model(input_ids=input_ids, output_hidden_states=True)
    save_file({
        "input_ids": input_ids.contiguous(),
        "last_hidden_state": r.hidden_states[-1].float().contiguous(),
        "logits": r.logits.float().contiguous(),
    }, str(out / "reference.safetensors"))
    print(f"{name}: {sum(p.numel() for p in model.parameters())} parameters")


if __name__ == "__main__":
    import transformers
    print("transformers", transformers.__version__, "torch", torch.__version__)
    qwen2("qwen2-tiny", tied=False, seed=1)
    qwen2("qwen2-tiny-tied", tied=True, seed=2)

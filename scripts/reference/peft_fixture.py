#!/usr/bin/env python3
"""A PEFT LoRA adapter on the tiny Qwen2 (tests/fixtures/models/qwen2-tiny) and its logits, for ogd's
LoRA tests; and `check DIR`: load an adapter that ogd saved into PEFT and print its logits' error.

    python3 scripts/reference/peft_fixture.py make
    python3 scripts/reference/peft_fixture.py check ADAPTER_DIR OGD_LOGITS.safetensors
"""
import pathlib
import sys

import torch
from peft import LoraConfig, PeftModel, get_peft_model
from safetensors.torch import load_file, save_file
from transformers import AutoModelForCausalLM

ROOT = pathlib.Path(__file__).resolve().parents[2] / "tests" / "fixtures" / "models"
BASE = ROOT / "qwen2-tiny"


def base():
    return AutoModelForCausalLM.from_pretrained(BASE, dtype=torch.float32, attn_implementation="eager").eval()


def inputs():
    return load_file(str(BASE / "reference.safetensors"))["input_ids"]


def make():
    torch.manual_seed(5)
    cfg = LoraConfig(r=4, lora_alpha=8, lora_dropout=0.0, target_modules=["q_proj", "v_proj", "down_proj"],
                     init_lora_weights=False, use_rslora=True, task_type="CAUSAL_LM")
    model = get_peft_model(base(), cfg).eval()
    out = ROOT / "qwen2-tiny-lora"
    model.save_pretrained(out)
    with torch.no_grad():
        logits = model(input_ids=inputs()).logits.float().contiguous()
    save_file({"logits": logits}, str(out / "reference.safetensors"))
    print(f"wrote {out}")


def check(adapter, ogd_logits):
    model = PeftModel.from_pretrained(base(), adapter).eval()
    with torch.no_grad():
        want = model(input_ids=inputs()).logits.float()
    got = load_file(ogd_logits)["logits"]
    rel = ((got - want).norm() / want.norm()).item()
    print(f"PEFT loaded {adapter}; relative logits error against ogd: {rel:.3e}")
    sys.exit(0 if rel < 1e-5 else 1)


if __name__ == "__main__":
    if sys.argv[1] == "make":
        make()
    else:
        check(sys.argv[2], sys.argv[3])

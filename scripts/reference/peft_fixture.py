#!/usr/bin/env python3
"""PEFT LoRA adapters and their logits, for ogd's LoRA tests: on the tiny Qwen2 (`make`), and on the
tiny Hugging Face-layout InternVL with adapters in the vision tower and the projector too
(`make-internvl`); `check`: load an adapter that ogd saved into PEFT and compare logits; `check-merged`:
load a model that `ogd export --merged` wrote into transformers alone and compare logits.

    python3 scripts/reference/peft_fixture.py make
    python3 scripts/reference/peft_fixture.py make-internvl
    python3 scripts/reference/peft_fixture.py check ADAPTER_DIR OGD_LOGITS.safetensors [qwen2|internvl]
    python3 scripts/reference/peft_fixture.py check-merged MODEL_DIR OGD_LOGITS.safetensors [qwen2|internvl]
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


INTERNVL = ROOT / "internvl-300m-hub"


def internvl_base():
    from transformers import InternVLForConditionalGeneration
    return InternVLForConditionalGeneration.from_pretrained(INTERNVL, dtype=torch.float32, attn_implementation="eager").eval()


def internvl_inputs():
    r = load_file(str(INTERNVL / "reference.safetensors"))
    return {"input_ids": r["input_ids"], "pixel_values": r["pixel_values"].float()}


def make_internvl():
    torch.manual_seed(6)
    # "q_proj" matches the LLM's and the vision tower's q_proj, as PEFT resolves names.
    cfg = LoraConfig(r=4, lora_alpha=8, lora_dropout=0.0, target_modules=["q_proj", "fc1", "projection_layer", "linear_1"],
                     init_lora_weights=False)
    model = get_peft_model(internvl_base(), cfg).eval()
    out = ROOT / "internvl-300m-hub-lora"
    model.save_pretrained(out)
    with torch.no_grad():
        logits = model(**internvl_inputs()).logits.float().contiguous()
    save_file({"logits": logits}, str(out / "reference.safetensors"))
    print(f"wrote {out}")


def check(adapter, ogd_logits, which="qwen2"):
    if which == "internvl":
        model = PeftModel.from_pretrained(internvl_base(), adapter).eval()
        with torch.no_grad():
            want = model(**internvl_inputs()).logits.float()
    else:
        model = PeftModel.from_pretrained(base(), adapter).eval()
        with torch.no_grad():
            want = model(input_ids=inputs()).logits.float()
    got = load_file(ogd_logits)["logits"]
    rel = ((got - want).norm() / want.norm()).item()
    print(f"PEFT loaded {adapter}; relative logits error against ogd: {rel:.3e}")
    sys.exit(0 if rel < 1e-5 else 1)


def check_merged(model_dir, ogd_logits, which="qwen2"):
    if which == "internvl":
        from transformers import InternVLForConditionalGeneration
        model = InternVLForConditionalGeneration.from_pretrained(model_dir, dtype=torch.float32, attn_implementation="eager").eval()
        with torch.no_grad():
            want = model(**internvl_inputs()).logits.float()
    else:
        model = AutoModelForCausalLM.from_pretrained(model_dir, dtype=torch.float32, attn_implementation="eager").eval()
        with torch.no_grad():
            want = model(input_ids=inputs()).logits.float()
    got = load_file(ogd_logits)["logits"]
    rel = ((got - want).norm() / want.norm()).item()
    print(f"transformers loaded {model_dir}; relative logits error against ogd: {rel:.3e}")
    sys.exit(0 if rel < 1e-5 else 1)


if __name__ == "__main__":
    if sys.argv[1] == "make":
        make()
    elif sys.argv[1] == "make-internvl":
        make_internvl()
    elif sys.argv[1] == "check-merged":
        check_merged(sys.argv[2], sys.argv[3], *sys.argv[4:5])
    else:
        check(sys.argv[2], sys.argv[3], *sys.argv[4:5])

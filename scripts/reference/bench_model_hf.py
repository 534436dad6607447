#!/usr/bin/env python3
"""The PyTorch equivalent of `ogd bench model`: transformers' Qwen2ForCausalLM with random bf16
weights, gradient checkpointing and a PEFT LoRA on all seven linears of every layer; one forward +
backward of next-token cross-entropy per step. Prints (and with --json writes) the same fields.

Run on the GPU machine beside ogd's bench (scripts/gpu-check.sh does both in one job):
    python3 scripts/reference/bench_model_hf.py [--layers N] [--seq 2048] [--json out.json]
    [--config CONFIG.json]   a Qwen2 config.json instead of Qwen2.5-7B's (as ogd's --config)
"""
import argparse
import json
import statistics
import time

import torch
from peft import LoraConfig, get_peft_model
from transformers import Qwen2Config, Qwen2ForCausalLM

# Qwen2.5-7B's decoder: the same numbers as ogd's built-in QWEN25_7B (trainer/src/bench/model.rs).
QWEN25_7B = dict(vocab_size=152064, hidden_size=3584, intermediate_size=18944, num_hidden_layers=28,
                 num_attention_heads=28, num_key_value_heads=4, rms_norm_eps=1e-6, rope_theta=1e6,
                 max_position_embeddings=32768, tie_word_embeddings=False)


def from_config(cls, cfg):
    """Random bf16 weights with SDPA attention; transformers 5 says `dtype`, 4.x `torch_dtype`."""
    try:
        return cls._from_config(cfg, dtype=torch.bfloat16, attn_implementation="sdpa")
    except TypeError:
        return cls._from_config(cfg, torch_dtype=torch.bfloat16, attn_implementation="sdpa")


def step_flops(c, batch, seq):
    """Model FLOPs of one step with a frozen base, as ogd counts them (docs/benchmarks.md)."""
    hd = c["hidden_size"] // c["num_attention_heads"]
    h, i, l = c["hidden_size"], c["intermediate_size"], c["num_hidden_layers"]
    q, kv = c["num_attention_heads"] * hd, c["num_key_value_heads"] * hd
    linear = l * (h * q + 2 * h * kv + q * h + 3 * h * i) + h * c["vocab_size"]
    tokens = batch * seq
    return tokens * 4 * linear + tokens * 6 * l * seq * q


def time_steps(step, iters, dev, fields, json_path):
    """Two warm-up steps, then `iters` synchronised ones under a fresh memory peak; print the report
    (ogd's fields: trainer/src/bench.rs `time_steps`) and write it to `json_path`. `fields` holds
    impl, layers, hidden, batch, seq, lora_r, trainable_params and flops (model FLOPs per step)."""
    sync = torch.cuda.synchronize if dev == "cuda" else (lambda: None)
    for _ in range(2):
        loss = step()
    sync()
    if dev == "cuda":
        torch.cuda.empty_cache()  # the timed steps' own peak (ogd's bench does the same)
        torch.cuda.reset_peak_memory_stats()
    times = []
    for _ in range(max(1, iters)):
        t = time.perf_counter()
        step()
        sync()
        times.append(time.perf_counter() - t)
    median = statistics.median(sorted(times))
    card = torch.cuda.get_device_name(0) if dev == "cuda" else "cpu"
    f = dict(fields)
    flops = f.pop("flops")
    tflops = flops / median / 1e12
    result = {
        "impl": f.pop("impl"), "card": card, **f, "flops": flops,
        "step_s": median, "tokens_per_s": f["batch"] * f["seq"] / median, "tflops": tflops,
        "mfu": tflops / 989.0 if ("H100" in card or "H200" in card) else None,
        "peak_allocated_gib": torch.cuda.max_memory_allocated() / 2**30 if dev == "cuda" else float("nan"),
        "peak_reserved_gib": torch.cuda.max_memory_reserved() / 2**30 if dev == "cuda" else float("nan"),
        "loss": loss,
    }
    print(json.dumps(result))
    if json_path:
        with open(json_path, "w") as out:
            json.dump(result, out)


def apply_liger(internvl=False):
    """Liger Kernel patched into transformers before the model is built, as its users do: Qwen2's RoPE,
    RMSNorm and SwiGLU, and the fused linear cross-entropy (no logits built); for InternVL also its
    forward (the fused loss) and the vision tower's LayerNorm. Returns the version."""
    import liger_kernel
    from liger_kernel.transformers import apply_liger_kernel_to_qwen2
    apply_liger_kernel_to_qwen2(rope=True, rms_norm=True, swiglu=True, cross_entropy=False, fused_linear_cross_entropy=not internvl)
    if internvl:
        from liger_kernel.transformers import apply_liger_kernel_to_internvl
        apply_liger_kernel_to_internvl(fused_linear_cross_entropy=True, rms_norm=True, layer_norm=True)
    from importlib.metadata import version
    return version("liger-kernel")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--layers", type=int)
    ap.add_argument("--seq", type=int, default=2048)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--lora-r", type=int, default=16)
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--json")
    ap.add_argument("--config")
    ap.add_argument("--liger", action="store_true", help="Liger Kernel patched in (the liger-kernel wheel)")
    ap.add_argument("--no-checkpointing", action="store_true", help="no activation recompute (NeMo's published setup)")
    a = ap.parse_args()
    impl = "transformers + peft" + (" + liger " + apply_liger() if a.liger else "") + ("" if a.no_checkpointing else " (gradient checkpointing)")

    c = dict(QWEN25_7B)
    if a.config:
        keep = set(QWEN25_7B) | {"head_dim"}
        c = {k: v for k, v in json.load(open(a.config)).items() if k in keep}
    if a.layers:
        c["num_hidden_layers"] = a.layers
    t0 = time.time()
    torch.manual_seed(0)
    dev = "cuda" if torch.cuda.is_available() else "cpu"  # CPU: a smoke test of the script only
    sync = torch.cuda.synchronize if dev == "cuda" else (lambda: None)
    with torch.device(dev):
        model = from_config(Qwen2ForCausalLM, Qwen2Config(**c))
    model.config.use_cache = False
    if not a.no_checkpointing:
        model.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
    targets = ["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"]
    # PEFT's defaults otherwise (adapters autocast to f32, as users get them).
    model = get_peft_model(model, LoraConfig(r=a.lora_r, lora_alpha=2 * a.lora_r, lora_dropout=0.0, target_modules=targets))
    model.train()
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    sync()
    print(f"built {c['num_hidden_layers']} layers, LoRA r={a.lora_r} ({trainable / 1e6:.1f} M trainable) in {time.time() - t0:.1f} s", flush=True)

    torch.manual_seed(1)
    ids = torch.randint(c["vocab_size"], (a.batch, a.seq), device=dev)

    def step():
        loss = model(input_ids=ids, labels=ids).loss
        loss.backward()
        model.zero_grad(set_to_none=True)
        return loss.item()

    time_steps(step, a.iters, dev, {
        "impl": impl, "layers": c["num_hidden_layers"], "hidden": c["hidden_size"],
        "batch": a.batch, "seq": a.seq, "lora_r": a.lora_r, "trainable_params": trainable,
        "flops": step_flops(c, a.batch, a.seq)}, a.json)

if __name__ == "__main__":
    main()

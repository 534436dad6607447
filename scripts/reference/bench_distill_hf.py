#!/usr/bin/env python3
"""The PyTorch equivalent of `ogd bench distill`, written as a transformers + PEFT user writes it:
InternVLForConditionalGeneration (InternVL3-8B shapes, random bf16 weights, HF layout), the vision
tower and LLM frozen, a PEFT LoRA (r=16, alpha=32) on all seven linears of every LLM layer, gradient
checkpointing, a trainable nn.Linear projection 3584 -> teacher hidden (8192); one step =
model(..., labels, output_hidden_states=True) -> CE over the reasoning tokens + MSE of the projected
last hidden states against the teacher's, backward, torch AdamW (fused). Same sample layout as ogd's:
[text | 5 x (<img> 256 <IMG_CONTEXT> </img>) | text] (256 per tile at 448 / 14), the loss on the last 300 tokens.

    python3 scripts/reference/bench_distill_hf.py [--layers N] [--batch 1] [--json out.json]
    [--liger]                Liger Kernel patched in (its fused loss never builds the logits)
    [--config CONFIG.json]   an InternVL config.json in the original layout instead of InternVL3-8B's
                             (with ogd's --model-config: the CPU smoke test, tests/tests/e2e/bench.rs)
"""
import json
import argparse
import time

import torch
import torch.nn.functional as F
from peft import LoraConfig, get_peft_model
from transformers import InternVLConfig, InternVLForConditionalGeneration

from bench_model_hf import apply_liger, from_config, step_flops, time_steps

IMG, IMG_START, IMG_END = 151667, 151665, 151666


def vision_flops(c, v, tiles):
    """As ogd's vision_flops (trainer/src/bench/distill.rs): text config c, vision config v."""
    ch, i, l = v["hidden_size"], v["intermediate_size"], v["num_hidden_layers"]
    grid = v["image_size"] // v["patch_size"]
    seq = grid * grid + 1  # patches + the class token: 1025 for 448 / 14
    tokens = seq * tiles
    per_token = l * (2 * (4 * ch * ch + 2 * ch * i)) + 2 * 2 * l * seq * ch
    projector = 2 * (4 * ch * c["hidden_size"] + c["hidden_size"] ** 2) * (grid * grid // 4) * tiles
    return tokens * per_token + projector


def tokens_per_tile(v, downsample_ratio=0.5):
    """<IMG_CONTEXT> tokens per tile: the patch grid after pixel shuffle (256 for 448 / 14), as ogd's
    image_tokens_per_tile (models/src/internvl.rs)."""
    grid = v["image_size"] // v["patch_size"]
    return int(grid * grid * downsample_ratio * downsample_ratio)


def from_original(path):
    """(text, vision, image token id) of an original-layout InternVL config.json, in HF's names."""
    o = json.load(open(path))
    llm, vis = o["llm_config"], o["vision_config"]
    text = {k: llm[k] for k in ("vocab_size", "hidden_size", "intermediate_size", "num_hidden_layers", "num_attention_heads",
                                "num_key_value_heads", "max_position_embeddings", "rms_norm_eps", "rope_theta") if k in llm}
    text.update(model_type="qwen2", tie_word_embeddings=False)
    if "rope_scaling" in llm:
        text["rope_scaling"] = {"rope_type": llm["rope_scaling"].get("type", llm["rope_scaling"].get("rope_type")), "factor": llm["rope_scaling"]["factor"]}
    vision = dict(hidden_size=vis["hidden_size"], num_hidden_layers=vis["num_hidden_layers"], num_attention_heads=vis["num_attention_heads"],
                  intermediate_size=vis["intermediate_size"], norm_type=vis.get("norm_type", "layer_norm"), use_qk_norm=vis.get("qk_normalization", False),
                  attention_bias=vis.get("qkv_bias", True), layer_norm_eps=vis.get("layer_norm_eps", 1e-6), image_size=vis.get("image_size", 448),
                  patch_size=vis.get("patch_size", 14), use_mean_pooling=True)
    return text, vision, o.get("image_token_id", 151667)


def internvl_config(config=None, layers=None):
    """(InternVLConfig, text, vision, image token id): InternVL3-8B's shapes in HF's names, or an
    original-layout config.json's; `layers` overrides the LLM's layer count."""
    text = dict(model_type="qwen2", vocab_size=151674, hidden_size=3584, intermediate_size=18944,
                num_hidden_layers=28, num_attention_heads=28, num_key_value_heads=4,
                max_position_embeddings=32768, rms_norm_eps=1e-6, rope_theta=1e6,
                rope_scaling={"rope_type": "dynamic", "factor": 2.0}, tie_word_embeddings=False)
    vision = dict(hidden_size=1024, num_hidden_layers=24, num_attention_heads=16, intermediate_size=4096,
                  norm_type="layer_norm", use_qk_norm=False, attention_bias=True, layer_norm_eps=1e-6,
                  image_size=448, patch_size=14, use_mean_pooling=True)
    img_id = IMG
    if config:
        text, vision, img_id = from_original(config)
    if layers:
        text["num_hidden_layers"] = layers
    cfg = InternVLConfig(vision_config=vision, text_config=text, image_token_id=img_id, image_seq_length=tokens_per_tile(vision),
                         downsample_ratio=0.5, vision_feature_layer=-1, tie_word_embeddings=False)
    return cfg, text, vision, img_id


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--layers", type=int)
    ap.add_argument("--tiles", type=int, default=5)
    ap.add_argument("--text", type=int, default=400)
    ap.add_argument("--reasoning", type=int, default=300)
    ap.add_argument("--teacher-hidden", type=int, default=8192)
    ap.add_argument("--batch", type=int, default=1, help="samples per optimizer step (accumulated over micro-batches)")
    ap.add_argument("--micro-batch", type=int, default=1, help="samples per forward, as a [B, T] batch (ogd's --micro-batch)")
    ap.add_argument("--no-checkpointing", action="store_true", help="keep every activation (ogd's --no-checkpointing)")
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--json")
    ap.add_argument("--config")
    ap.add_argument("--liger", action="store_true", help="Liger Kernel patched into InternVL and Qwen2 before the model is built")
    a = ap.parse_args()
    assert a.batch % a.micro_batch == 0, "--batch must be a multiple of --micro-batch"
    impl = "transformers + peft" + (" + liger " + apply_liger(internvl=True) if a.liger else "") + ("" if a.no_checkpointing else " (gradient checkpointing)")
    if a.micro_batch > 1:
        impl += f", {a.micro_batch} samples a forward"

    cfg, text, vision, img_id = internvl_config(a.config, a.layers)
    vocab, hidden = text["vocab_size"], text["hidden_size"]
    dev = "cuda" if torch.cuda.is_available() else "cpu"  # CPU: a smoke test of the script only
    sync = torch.cuda.synchronize if dev == "cuda" else (lambda: None)
    t0 = time.time()
    torch.manual_seed(0)
    with torch.device(dev):
        model = from_config(InternVLForConditionalGeneration, cfg)
        proj = torch.nn.Linear(hidden, a.teacher_hidden, dtype=torch.bfloat16)
    model.config.use_cache = False
    if not a.no_checkpointing:
        model.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
    targets = r".*language_model.*\.(q_proj|k_proj|v_proj|o_proj|gate_proj|up_proj|down_proj)"
    model = get_peft_model(model, LoraConfig(r=16, lora_alpha=32, lora_dropout=0.0, target_modules=targets))
    model.train()
    params = [p for p in model.parameters() if p.requires_grad] + list(proj.parameters())
    opt = torch.optim.AdamW(params, lr=5e-5, fused=(dev == "cuda"))
    trainable = sum(p.numel() for p in params)
    sync()
    print(f"built the student ({text['num_hidden_layers']} LLM layers), {trainable / 1e6:.1f} M trainable, in {time.time() - t0:.1f} s", flush=True)

    torch.manual_seed(3)
    lead = max(1, a.text - a.reasoning)
    # As ogd's: text ids below 150,000 and never the image token; <img> </img> taken modulo the vocabulary.
    def text_ids(n):
        t = torch.randint(min(vocab, 150000), (n,))
        return torch.where(t == img_id, (t + 1) % min(vocab, 150000), t)
    img = torch.cat([torch.tensor([IMG_START % vocab]), torch.full((tokens_per_tile(vision),), img_id), torch.tensor([IMG_END % vocab])])
    mb = a.micro_batch
    ids = torch.cat([text_ids(lead)] + [img] * a.tiles + [text_ids(a.reasoning)]).unsqueeze(0).expand(mb, -1).contiguous().to(dev)
    seq = ids.shape[1]
    labels = torch.full_like(ids, -100)
    labels[:, -a.reasoning:] = ids[:, -a.reasoning:]
    pixels = torch.randn(a.tiles * mb, 3, 448, 448, device=dev, dtype=torch.bfloat16)
    teacher = torch.randn(mb, a.reasoning, a.teacher_hidden, device=dev, dtype=torch.bfloat16)

    def step():
        total = 0.0
        for _ in range(a.batch // mb):
            out = model(input_ids=ids, pixel_values=pixels, labels=labels, output_hidden_states=True)
            # The hidden states that predict the reasoning tokens (shifted by one, as the labels).
            h = out.hidden_states[-1][:, seq - a.reasoning - 1: seq - 1]
            embed = F.mse_loss(proj(h).float(), teacher.float())
            loss = (out.loss + embed) / (a.batch // mb)
            loss.backward()
            total += loss.item()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        opt.zero_grad(set_to_none=True)
        return total

    time_steps(step, a.iters, dev, {
        "impl": impl, "layers": text["num_hidden_layers"], "hidden": hidden,
        "batch": a.batch, "seq": seq, "lora_r": 16, "trainable_params": trainable,
        "flops": step_flops(text, a.batch, seq) + vision_flops(text, vision, a.tiles * a.batch)}, a.json)

if __name__ == "__main__":
    main()

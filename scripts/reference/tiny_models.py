#!/usr/bin/env python3
"""Tiny random models and transformers' outputs on them, for ogd's model fidelity tests.

Qwen2ForCausalLM (untied and tied), and InternVLForConditionalGeneration in both vision styles (300M:
LayerNorm + qkv bias; 6B: RMSNorm + qk-norm) written in every on-disk layout ogd must read: the hub /
transformers-5 layout that save_pretrained writes, the in-memory layout of transformers 4.52-4.57, and
the original OpenGVLab InternVLChatModel layout (keys renamed and q/k/v fused by this script, config in the
original format), all with the same weights, so one reference serves a style.

For each model: save_pretrained() into tests/fixtures/models/<name>/ (config.json + model.safetensors,
exactly the files a real checkpoint has), and reference.safetensors there with the inputs and
transformers' last_hidden_state (after the final norm) and logits, float32, eager attention.

    pip install torch transformers safetensors && python3 scripts/reference/tiny_models.py
"""
import json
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
    # Greedy generation, batched with left padding, as `generate` does it: the tokens after each prompt,
    # up to and including the stop token.
    prompts = [[5, 17, 42, 9], [100, 3], [250, 251, 252, 253, 254, 255, 7]]
    stop, pad, max_new = 11, 0, 12
    width = max(len(p) for p in prompts)
    ids = torch.tensor([[pad] * (width - len(p)) + p for p in prompts])
    mask = torch.tensor([[0] * (width - len(p)) + [1] * len(p) for p in prompts])
    with torch.no_grad():
        gen = model.generate(input_ids=ids, attention_mask=mask, max_new_tokens=max_new, do_sample=False,
                             eos_token_id=stop, pad_token_id=pad)
    outs = []
    for row in gen[:, width:].tolist():
        out = []
        for t in row:
            out.append(t)
            if t == stop:
                break
        outs.append(out)
    (out_dir := ROOT / name).joinpath("generate.json").write_text(json.dumps(
        {"prompts": prompts, "stop": stop, "pad": pad, "max_new_tokens": max_new, "greedy": outs}))
    print(f"{name}: {sum(p.numel() for p in model.parameters())} parameters, greedy {outs}")


def perturb(model):
    """Random biases, norms and layer scales: transformers' init would leave them 0 or 1 and hide a bug."""
    with torch.no_grad():
        for n, p in model.named_parameters():
            if n.endswith("bias") or "norm" in n or "lambda" in n:
                p.add_(torch.randn_like(p) * 0.1)


IMAGE_TOKEN = 300


def internvl(style, seed):
    from transformers import InternVLConfig, InternVLForConditionalGeneration
    torch.manual_seed(seed)
    six_b = style == "6b"
    vision = dict(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=64,
                  norm_type="rms_norm" if six_b else "layer_norm", use_qk_norm=six_b, attention_bias=not six_b,
                  layer_norm_eps=1e-6, image_size=448, patch_size=14, use_mean_pooling=True)
    text = dict(model_type="qwen2", vocab_size=320, hidden_size=64, intermediate_size=112, num_hidden_layers=2,
                num_attention_heads=4, num_key_value_heads=2, max_position_embeddings=2048, rms_norm_eps=1e-6,
                rope_theta=1_000_000.0, tie_word_embeddings=False)
    cfg = InternVLConfig(vision_config=vision, text_config=text, image_token_id=IMAGE_TOKEN, image_seq_length=256,
                         downsample_ratio=0.5, vision_feature_layer=-1, tie_word_embeddings=False)
    cfg._attn_implementation = "eager"
    model = InternVLForConditionalGeneration(cfg).eval()
    perturb(model)
    hub = ROOT / f"internvl-{style}-hub"
    model.save_pretrained(hub, safe_serialization=True)
    # Inputs: text, an image of 1 tile, text, an image of 1 tile, text (<img>=301, </img>=302).
    g = torch.Generator().manual_seed(seed + 1)
    def text_ids(n):
        return torch.randint(0, 299, (n,), generator=g)
    img = torch.cat([torch.tensor([301]), torch.full((256,), IMAGE_TOKEN), torch.tensor([302])])
    input_ids = torch.cat([text_ids(5), img, text_ids(3), img, text_ids(4)]).unsqueeze(0)
    # Stored as f16 (half the fixture size); the reference is computed from exactly these values.
    pixel_values = torch.randn(2, 3, 448, 448, generator=g).half().float()
    with torch.no_grad():
        r = model(input_ids=input_ids, pixel_values=pixel_values, output_hidden_states=True)
    save_file({"input_ids": input_ids.contiguous(), "pixel_values": pixel_values.half().contiguous(),
               "last_hidden_state": r.hidden_states[-1].float().contiguous(), "logits": r.logits.float().contiguous()},
              str(hub / "reference.safetensors"))
    from safetensors.torch import load_file
    sd = load_file(str(hub / "model.safetensors"))
    cfg_json = json.loads((hub / "config.json").read_text())
    # In-memory layout (transformers 4.52-4.57 save_pretrained).
    if style == "300m":
        inmem = {}
        for k, v in sd.items():
            if k.startswith("language_model.model."):
                k = "model.language_model." + k[len("language_model.model."):]
            elif k == "language_model.lm_head.weight":
                k = "lm_head.weight"
            else:
                k = "model." + k
            inmem[k] = v
        out = ROOT / f"internvl-{style}-inmem"
        out.mkdir(parents=True, exist_ok=True)
        save_file(inmem, str(out / "model.safetensors"), metadata={"format": "pt"})
        (out / "config.json").write_text(json.dumps(cfg_json, indent=1))
    # Original OpenGVLab layout.
    C = vision["hidden_size"]
    orig = {}
    for k, v in sd.items():
        if k.startswith("language_model."):
            orig[k] = v
            continue
        n = k
        for a, b in [("vision_tower.", "vision_model."), ("embeddings.cls_token", "embeddings.class_embedding"),
                     ("embeddings.patch_embeddings.projection", "embeddings.patch_embedding"),
                     ("embeddings.position_embeddings", "embeddings.position_embedding"), ("encoder.layer.", "encoder.layers."),
                     ("layernorm_before", "norm1"), ("layernorm_after", "norm2"), ("attention.projection_layer", "attn.proj"),
                     ("attention.q_norm", "attn.q_norm"), ("attention.k_norm", "attn.k_norm"), ("lambda_1", "ls1"), ("lambda_2", "ls2"),
                     ("multi_modal_projector.layer_norm", "mlp1.0"), ("multi_modal_projector.linear_1", "mlp1.1"),
                     ("multi_modal_projector.linear_2", "mlp1.3")]:
            n = n.replace(a, b)
        if ".attention.q_proj." in n or ".attention.k_proj." in n or ".attention.v_proj." in n:
            continue  # fused below
        orig[n] = v
    for i in range(vision["num_hidden_layers"]):
        pre = f"vision_tower.encoder.layer.{i}.attention."
        for part in ["weight", "bias"]:
            if pre + "q_proj." + part in sd:
                orig[f"vision_model.encoder.layers.{i}.attn.qkv.{part}"] = torch.cat([sd[pre + p + "_proj." + part] for p in "qkv"], 0).contiguous()
    out = ROOT / f"internvl-{style}-original"
    out.mkdir(parents=True, exist_ok=True)
    save_file(orig, str(out / "model.safetensors"), metadata={"format": "pt"})
    llm = dict(text, architectures=["Qwen2ForCausalLM"])
    llm.pop("model_type")
    llm["model_type"] = "qwen2"
    original_cfg = {
        "architectures": ["InternVLChatModel"], "model_type": "internvl_chat", "downsample_ratio": 0.5,
        "select_layer": -1, "ps_version": "v2", "force_image_size": 448, "template": "internvl2_5",
        "image_token_id": IMAGE_TOKEN,
        "vision_config": {"model_type": "intern_vit_6b", "hidden_size": C, "num_hidden_layers": vision["num_hidden_layers"],
                          "num_attention_heads": 2, "intermediate_size": 64, "qkv_bias": not six_b,
                          "qk_normalization": six_b, "norm_type": vision["norm_type"], "layer_norm_eps": 1e-6,
                          "image_size": 448, "patch_size": 14, "hidden_act": "gelu", "use_flash_attn": False},
        "llm_config": llm,
    }
    (out / "config.json").write_text(json.dumps(original_cfg, indent=1))
    print(f"internvl {style}: {sum(p.numel() for p in model.parameters())} parameters, keys {len(sd)}")


if __name__ == "__main__":
    import transformers
    print("transformers", transformers.__version__, "torch", torch.__version__)
    qwen2("qwen2-tiny", tied=False, seed=1)
    qwen2("qwen2-tiny-tied", tied=True, seed=2)
    internvl("300m", seed=3)
    internvl("6b", seed=4)

#!/usr/bin/env python3
"""The PyTorch equivalent of `ogd bench decoder`, as a transformers user writes it: the RealNum decoder
over InternVLForConditionalGeneration (InternVL3-1B shapes, random bf16 weights, HF layout): the prompt's
embeddings with the tiles' written in, a [STATE] token (Conv1d + ReLU stack over the 16 past states, then
nn.Linear), a trainable [ACTION] query, the LLM (SDPA attention), and an nn.GRUCell that rolls out the 20
waypoints from the [ACTION] output. First the latency of one prediction at batch 1 (host sample in,
waypoints on the host), then one training step: the LLM and head trained, the vision tower frozen,
gradient checkpointing, the worst-axis loss (ego axes, speed-scaled tolerances) as a torch composite,
torch AdamW (fused). Same sample layout as ogd's: [text | 5 x (<img> 256 <IMG_CONTEXT> </img>)].

    python3 scripts/reference/bench_decoder_hf.py [--tiles 5] [--text 400] [--iters 10] [--json out.json]
    [--config CONFIG.json] [--head-config realnum.json]   (with ogd's: the CPU smoke test, tests/tests/e2e/bench.rs)
"""
import argparse
import json
import statistics
import time

import torch
from torch import nn
from transformers import InternVLConfig, InternVLForConditionalGeneration

from bench_distill_hf import IMG, IMG_END, IMG_START, from_original, tokens_per_tile, vision_flops
from bench_model_hf import from_config, time_steps

# InternVL3-1B: InternViT-300M and Qwen2.5-0.5B (as ogd's internvl3_1b(), trainer/src/bench/decoder.rs).
TEXT_1B = dict(model_type="qwen2", vocab_size=151674, hidden_size=896, intermediate_size=4864, num_hidden_layers=24,
               num_attention_heads=14, num_key_value_heads=2, max_position_embeddings=32768, rms_norm_eps=1e-6,
               rope_theta=1e6, rope_scaling={"rope_type": "dynamic", "factor": 2.0}, tie_word_embeddings=False)
VISION_300M = dict(hidden_size=1024, num_hidden_layers=24, num_attention_heads=16, intermediate_size=4096,
                   norm_type="layer_norm", use_qk_norm=False, attention_bias=True, layer_norm_eps=1e-6,
                   image_size=448, patch_size=14, use_mean_pooling=True)
# ogd's RealNumConfig::default().
HEAD = {"state_channels": [64, 128], "kernel_size": 3, "gru_hidden": 256,
        "state_scale": [10.0, 10.0, 10.0, 10.0, 5.0, 5.0], "position_scale": 5.0}
# rfs.rs: tolerances at 3 s and 5 s, and the speed scale.
TAU_LAT, TAU_LNG, FLOOR = (1.0, 1.8), (4.0, 7.2), 0.25


class Head(nn.Module):
    def __init__(self, hidden, cfg):
        super().__init__()
        convs, c_in = [], 6
        for c in cfg["state_channels"]:
            convs.append(nn.Conv1d(c_in, c, cfg["kernel_size"], padding=cfg["kernel_size"] // 2))
            c_in = c
        self.convs = nn.ModuleList(convs)
        self.proj = nn.Linear(c_in * 16, hidden)
        self.action_query = nn.Parameter(torch.randn(hidden) * 0.02)
        g = cfg["gru_hidden"]
        self.init = nn.Linear(hidden, g)
        self.gru = nn.GRUCell(2, g)
        self.out = nn.Linear(g, 2)
        self.register_buffer("scale", torch.tensor(cfg["state_scale"]))
        self.pos_scale = cfg["position_scale"]

    def state(self, past):
        x = (past / self.scale).transpose(1, 2)
        for conv in self.convs:
            x = torch.relu(conv(x))
        return self.proj(x.reshape(x.shape[0], -1))

    def waypoints(self, action):
        h = torch.tanh(self.init(action))
        prev = torch.zeros(action.shape[0], 2, device=action.device)
        out = []
        for _ in range(20):
            h = self.gru(prev / self.pos_scale, h)
            prev = prev + self.out(h) * self.pos_scale
            out.append(prev)
        return torch.stack(out, 1)


def tau_table(anchors):
    t = [(k + 1) / 4 for k in range(20)]
    return torch.tensor([anchors[0] * max(x / 3, FLOOR) if k <= 11 else anchors[0] + (anchors[1] - anchors[0]) * (x - 3) / 2
                         for k, x in enumerate(t)])


def worst_axis(pred, target, v0):
    """The worst-axis loss with ego axes and speed-scaled tolerances (ops/src/worst_axis.rs)."""
    s = (0.5 + 0.5 * (v0 - 1.4) / (11.0 - 1.4)).clamp(0.5, 1.0).unsqueeze(1)
    e = pred.float() - target
    lat = e[..., 1].abs() / (tau_table(TAU_LAT).to(e.device) * s)
    lng = e[..., 0].abs() / (tau_table(TAU_LNG).to(e.device) * s)
    return torch.maximum(lat, lng).mean()


def step_flops(c, seq):
    """As ogd's decoder step_flops: 6 x the LLM's linear parameters per token, plus attention."""
    hd = c["hidden_size"] // c["num_attention_heads"]
    h, i, l = c["hidden_size"], c["intermediate_size"], c["num_hidden_layers"]
    q, kv = c["num_attention_heads"] * hd, c["num_key_value_heads"] * hd
    linear = l * (h * q + 2 * h * kv + q * h + 3 * h * i)
    return seq * 6 * linear + seq * 6 * l * seq * q


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--tiles", type=int, default=5)
    ap.add_argument("--text", type=int, default=400)
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--batch", type=int, default=1, help="frames per optimizer step (accumulated over micro-batches)")
    ap.add_argument("--micro-batch", type=int, default=1, help="frames per forward, as one batch (ogd's --micro-batch)")
    ap.add_argument("--json")
    ap.add_argument("--config")
    ap.add_argument("--head-config")
    a = ap.parse_args()
    text, vision, img_id = (from_original(a.config) if a.config else (dict(TEXT_1B), dict(VISION_300M), IMG))
    head_cfg = json.load(open(a.head_config)) if a.head_config else HEAD
    vocab, hidden = text["vocab_size"], text["hidden_size"]
    cfg = InternVLConfig(vision_config=vision, text_config=text, image_token_id=img_id, image_seq_length=tokens_per_tile(vision),
                         downsample_ratio=0.5, vision_feature_layer=-1, tie_word_embeddings=False)
    dev = "cuda" if torch.cuda.is_available() else "cpu"  # CPU: a smoke test of the script only
    dtype = torch.bfloat16 if dev == "cuda" else torch.float32
    sync = torch.cuda.synchronize if dev == "cuda" else (lambda: None)
    t0 = time.time()
    torch.manual_seed(0)
    with torch.device(dev):
        model = from_config(InternVLForConditionalGeneration, cfg).to(dtype)
        head = Head(hidden, head_cfg)
    model.config.use_cache = False
    lm = model.model.language_model
    lm.config.use_cache = False
    lm.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
    # The vision tower, projector and token embeddings frozen; the LLM's layers and norm, and the head, trained.
    for p in model.parameters():
        p.requires_grad_(False)
    for p in list(lm.layers.parameters()) + list(lm.norm.parameters()):
        p.requires_grad_(True)
    params = [p for p in model.parameters() if p.requires_grad] + list(head.parameters())
    opt = torch.optim.AdamW(params, lr=1e-5, fused=(dev == "cuda"))
    trainable = sum(p.numel() for p in params)
    sync()
    print(f"built the decoder ({text['num_hidden_layers']} LLM layers), {trainable / 1e6:.1f} M trainable, in {time.time() - t0:.1f} s", flush=True)

    ids = [(i * 7919 + 13) % min(vocab, 150000) for i in range(a.text)]
    ids = [t + 1 if t == img_id else t for t in ids]
    for _ in range(a.tiles):
        ids += [IMG_START % vocab] + [img_id] * tokens_per_tile(vision) + [IMG_END % vocab]
    assert a.batch % a.micro_batch == 0, "--batch must be a multiple of --micro-batch"
    mb = a.micro_batch
    one = torch.tensor([ids], device=dev)
    seq = one.shape[1] + 2
    pixels_host = torch.randn(a.tiles, 3, 448, 448)
    past_host = torch.tensor([[(t - 15) * 1.25, 0.0, 5.0, 0.0, 0.0, 0.0] for t in range(16)]).unsqueeze(0)
    target = torch.tensor([[1.25 * (k + 1), 0.0] for k in range(20)], device=dev).unsqueeze(0)
    v0 = torch.tensor([5.0], device=dev)

    def forward(pixels, past, ids=one):
        with torch.no_grad():
            embeds = model.get_input_embeddings()(ids)
            img = model.get_image_features(pixel_values=pixels, vision_feature_layer=-1, vision_feature_select_strategy="default")
            img = getattr(img, "pooler_output", img)  # transformers 5 returns an output object
            embeds = embeds.masked_scatter((ids == img_id).unsqueeze(-1), img.reshape(-1, hidden).to(embeds.dtype))
        state = head.state(past).to(dtype).unsqueeze(1)
        action = head.action_query.to(dtype).view(1, 1, hidden).expand(ids.shape[0], 1, hidden)
        seq_in = torch.cat([embeds, state, action], 1)
        out = lm(inputs_embeds=seq_in).last_hidden_state
        return head.waypoints(out[:, -1].float())

    def predict():
        with torch.no_grad():
            wp = forward(pixels_host.to(dev, dtype), past_host.to(dev))
            return wp.float().cpu()

    model.eval()
    for _ in range(2):
        predict()
    lat = []
    for _ in range(max(1, a.iters)):
        t = time.perf_counter()
        predict()
        lat.append((time.perf_counter() - t) * 1e3)
    latency = statistics.median(lat)
    print(f"decoder inference at batch 1 ({a.tiles} tiles, {seq} tokens): median {latency:.2f} ms over {len(lat)} runs", flush=True)

    model.train()
    # A micro-batch: the same frame mb times, one forward.
    pixels, past = pixels_host.to(dev, dtype).repeat(mb, 1, 1, 1), past_host.to(dev).expand(mb, -1, -1).contiguous()
    ids_mb, target_mb, v0_mb = one.expand(mb, -1).contiguous(), target.expand(mb, -1, -1), v0.expand(mb)

    def step():
        for _ in range(a.batch // mb):
            loss = worst_axis(forward(pixels, past, ids_mb), target_mb, v0_mb) / (a.batch // mb)
            loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        opt.zero_grad(set_to_none=True)
        return loss.item()

    time_steps(step, a.iters, dev, {
        "impl": "transformers (gradient checkpointing)" + (f", {mb} frames a forward" if mb > 1 else ""), "layers": text["num_hidden_layers"], "hidden": hidden,
        "batch": a.batch, "seq": seq, "lora_r": 0, "trainable_params": trainable, "latency_ms": latency, "tiles": a.tiles,
        "flops": a.batch * (step_flops(text, seq) + vision_flops(text, vision, a.tiles))}, a.json)


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""The PyTorch equivalent of `ogd bench generate`: transformers' InternVLForConditionalGeneration at
InternVL3-8B's shape (random bf16 weights, SDPA; a merged LoRA changes no shape or cost, so none is
added), greedy `generate` after a prompt of 5 x (<img> 256 <IMG_CONTEXT> </img>) + 100 text tokens,
300 new tokens (min_new_tokens: no early stop), at batch 1, 8, 32, 64, with transformers' dynamic KV
cache and with its static one (`cache_implementation="static"`). Per row: the prefill (generate of
one token), ms per new token ((t(300) - t(1)) / 299), tokens/s, peak allocated memory.

    python3 scripts/reference/bench_generate_hf.py [--layers N] [--batches 1,8,32,64] [--new 300]
        [--caches dynamic,static] [--json out.json] [--config CONFIG.json]
"""
import argparse
import json
import time

import torch
from transformers import InternVLForConditionalGeneration

from bench_distill_hf import IMG_START, IMG_END, internvl_config, tokens_per_tile
from bench_model_hf import from_config


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--layers", type=int)
    ap.add_argument("--tiles", type=int, default=5)
    ap.add_argument("--text", type=int, default=100)
    ap.add_argument("--new", type=int, default=300)
    ap.add_argument("--batches", default="1,8,32,64")
    ap.add_argument("--caches", default="dynamic,static")
    ap.add_argument("--json")
    ap.add_argument("--config")
    a = ap.parse_args()

    cfg, text, vision, img_id = internvl_config(a.config, a.layers)
    vocab = text["vocab_size"]
    dev = "cuda" if torch.cuda.is_available() else "cpu"  # CPU: a smoke test of the script only
    dtype = torch.bfloat16 if dev == "cuda" else torch.float32
    sync = torch.cuda.synchronize if dev == "cuda" else (lambda: None)
    torch.manual_seed(0)
    t0 = time.time()
    with torch.device(dev):
        model = from_config(InternVLForConditionalGeneration, cfg).to(dtype)
    model.eval()
    sync()
    print(f"built the model ({text['num_hidden_layers']} LLM layers) in {time.time() - t0:.1f} s", flush=True)

    batches = [int(b) for b in a.batches.split(",")]
    torch.manual_seed(3)
    img = torch.cat([torch.tensor([IMG_START % vocab]), torch.full((tokens_per_tile(vision),), img_id), torch.tensor([IMG_END % vocab])])

    def prompt():
        t = torch.randint(min(vocab, 150000), (a.text,))
        t = torch.where(t == img_id, (t + 1) % min(vocab, 150000), t)
        return torch.cat([img] * a.tiles + [t])

    top = max(batches)
    ids_all = torch.stack([prompt() for _ in range(top)]).to(dev)
    side = vision["image_size"]
    pixels_all = torch.randn(top * a.tiles, 3, side, side, device=dev, dtype=dtype)

    def generate(b, new, cache):
        ids = ids_all[:b]
        kw = dict(input_ids=ids, attention_mask=torch.ones_like(ids), pixel_values=pixels_all[: b * a.tiles],
                  max_new_tokens=new, min_new_tokens=new, do_sample=False, pad_token_id=0)
        if cache != "dynamic":
            kw["cache_implementation"] = cache
        sync()
        t = time.perf_counter()
        with torch.no_grad():
            out = model.generate(**kw)
        sync()
        return time.perf_counter() - t, out.shape[1] - ids.shape[1]

    rows = []
    caches = a.caches.split(",")
    for cache in caches:
        try:
            generate(1, 4, cache)  # warm-up
        except Exception as e:  # a cache this transformers cannot use for InternVL: say so, go on
            print(f"cache {cache}: {type(e).__name__}: {e}", flush=True)
            rows.append({"cache": cache, "error": f"{type(e).__name__}: {e}"})
            continue
        for b in batches:
            if dev == "cuda":
                torch.cuda.empty_cache()
                torch.cuda.reset_peak_memory_stats()
            try:
                prefill, _ = generate(b, 1, cache)
                total, made = generate(b, a.new, cache)
            except Exception as e:
                print(f"batch {b} cache {cache}: {type(e).__name__}: {e}", flush=True)
                rows.append({"cache": cache, "batch": b, "error": f"{type(e).__name__}: {e}"})
                continue
            per_token = max(total - prefill, 0.0) / max(1, a.new - 1)
            peak = torch.cuda.max_memory_allocated() / 2**30 if dev == "cuda" else None
            row = {"cache": cache, "batch": b, "prompt_tokens": ids_all.shape[1], "new_tokens": made, "prefill_s": prefill,
                   "total_s": total, "ms_per_token": per_token * 1e3, "tokens_per_s": b / per_token if per_token > 0 else None,
                   "peak_allocated_gib": peak}
            print(f"batch {b:>3} {cache:<8}: prefill {prefill:.3f} s, {per_token * 1e3:.2f} ms/token, "
                  f"{b / per_token if per_token > 0 else float('nan'):.0f} tokens/s, peak {peak if peak is None else f'{peak:.2f} GiB'}", flush=True)
            rows.append(row)
    card = torch.cuda.get_device_name(0) if dev == "cuda" else "cpu"
    result = {"impl": "transformers generate", "card": card, "layers": text["num_hidden_layers"], "tiles": a.tiles,
              "text": a.text, "rows": rows}
    print(json.dumps(result))
    if a.json:
        with open(a.json, "w") as out:
            json.dump(result, out)


if __name__ == "__main__":
    main()

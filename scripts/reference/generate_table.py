#!/usr/bin/env python3
"""The generation table of docs/benchmarks.md from `bench_generate_hf.py --json` and `ogd bench
generate --json`: per batch, ms per new token and tokens/s of every transformers cache and ogd decode
path, ogd's speed-up over transformers' best, the memory bound and the prefill.

    python3 scripts/reference/generate_table.py HF.json OGD.json
"""
import json
import sys


def main():
    hf, ogd = (json.load(open(p)) for p in sys.argv[1:3])
    print(f"card: {ogd['card']} (transformers: {hf['card']}); prompt {ogd['prompt_tokens']} tokens "
          f"({ogd['tiles']} tiles + {ogd['text']} text), LoRA r={ogd['lora_r']} {ogd['lora']}; copy bandwidth "
          f"{ogd['copy_gb_per_s'] or float('nan'):.0f} GB/s\n")
    best_hf = {}
    print("| implementation | batch | prefill (s) | ms / token | tokens/s | vs best transformers | bound ms | of bound | peak GiB | = plain |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in hf["rows"]:
        if "error" in r:
            print(f"| transformers ({r['cache']} cache) | {r.get('batch', '-')} | error: {r['error'][:80]} | | | | | | | |")
            continue
        b = r["batch"]
        best_hf[b] = min(best_hf.get(b, float("inf")), r["ms_per_token"])
        peak = f"{r['peak_allocated_gib']:.2f}" if r.get("peak_allocated_gib") is not None else "-"
        print(f"| transformers ({r['cache']} cache) | {b} | {r['prefill_s']:.3f} | {r['ms_per_token']:.2f} | {r['tokens_per_s']:.0f} | | | | {peak} | |")
    for r in ogd["rows"]:
        b = r["batch"]
        if "error" in r:
            print(f"| ogd ({r['path']}) | {b} | error: {r['error'][:80]} | | | | | | | |")
            continue
        vs = f"{best_hf[b] / r['ms_per_token']:.2f}x" if b in best_hf else "-"
        bound = f"{r['bound_ms_per_token']:.2f}" if r.get("bound_ms_per_token") else "-"
        of = f"{100 * r['of_bound']:.0f}%" if r.get("of_bound") else "-"
        peak = f"{r['peak_allocated_gib']:.2f}" if r.get("peak_allocated_gib") is not None else "-"
        eq = {True: "yes", False: f"no (token {r['first_divergence']})", None: "-"}[r.get("matches_plain")]
        print(f"| ogd ({r['path']}, ran {r['ran_as']}) | {b} | {r['prefill_s']:.3f} | {r['ms_per_token']:.2f} | {r['tokens_per_s']:.0f} | {vs} | {bound} | {of} | {peak} | {eq} |")
    if ogd.get("failures"):
        print("\nfailures: " + "; ".join(ogd["failures"]))
        sys.exit(1)


if __name__ == "__main__":
    main()

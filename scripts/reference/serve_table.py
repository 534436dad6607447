#!/usr/bin/env python3
"""Issue 38's serve row of docs/benchmarks.md from `ogd bench generate --json` (the batch-32 tokens/s to
hold the server to, best decode path) and one or more `ogd bench serve --json`: per serve run, new
tokens/s under load and its share of that, time to first token p50 / p99 and p99 over the idle server's.

    python3 scripts/reference/serve_table.py GENERATE.json SERVE.json [SERVE.json ...]
"""
import json
import sys


def main():
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    gen = json.load(open(sys.argv[1]))
    runs = [json.load(open(p)) for p in sys.argv[2:]]
    clients = runs[0]["clients"]
    rows = [r for r in gen["rows"] if r.get("batch") == clients and "tokens_per_s" in r]
    if not rows:
        sys.exit(f"{sys.argv[1]}: no bench-generate row at batch {clients} (run it with --batches ...,{clients})")
    best = max(rows, key=lambda r: r["tokens_per_s"])
    print(f"card: {runs[0]['card']}; `ogd bench generate` at batch {clients}: {best['tokens_per_s']:,.0f} tokens/s "
          f"({best['path']} path)\n")
    print("| server | clients x requests | new tokens/s | of bench generate | TTFT p50 (s) | TTFT p99 (s) | idle TTFT (s) | p99 / idle |")
    print("|---|---|---|---|---|---|---|---|")
    for r in runs:
        print(f"| {r['batching']} batching, {r['decode']} decode | {r['clients']} x {r['requests'] // r['clients']} | "
              f"{r['tokens_per_s']:,.0f} | {r['tokens_per_s'] / best['tokens_per_s']:.2f}x | {r['ttft_p50_s']:.3f} | "
              f"{r['ttft_p99_s']:.3f} | {r['idle_ttft_s']:.3f} | {r['p99_over_idle']:.1f}x |")


if __name__ == "__main__":
    main()

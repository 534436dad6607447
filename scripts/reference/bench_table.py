#!/usr/bin/env python3
"""A markdown table of `ogd bench model|distill` results and their PyTorch references (JSON files
as the benches write them with --json), with each row's ratio to the first (the reference).
    python3 scripts/reference/bench_table.py REF.json OGD.json [MORE.json ...]
"""
import json
import sys


def main():
    import os
    missing = [p for p in sys.argv[1:] if not os.path.exists(p)]
    for p in missing:
        print(f"(no {p}: that run did not finish)")
    rows = [json.load(open(p)) for p in sys.argv[1:] if p not in missing]
    if not rows:
        sys.exit("usage: bench_table.py REF.json OGD.json ...")
    ref = rows[0]
    print(f"card: {ref['card']}; layers {ref['layers']}, hidden {ref['hidden']}, batch {ref['batch']}, seq {ref['seq']}, LoRA r={ref['lora_r']}")
    print()
    print("| implementation | step (s) | tokens/s | vs ref | MFU | peak allocated (GiB) | vs ref | peak reserved (GiB) |")
    print("|---|---|---|---|---|---|---|---|")
    def num(v, f):
        # Memory is null (ogd) or NaN (PyTorch) on the CPU smoke runs: no CUDA allocator there.
        return "n/a" if v is None or v != v else format(v, f)

    def ratio(a, b):
        return "n/a" if None in (a, b) or a != a or b != b or b == 0 else f"{a / b:.2f}x"

    for r in rows:
        mfu = f"{100 * r['mfu']:.1f} %" if r.get("mfu") is not None else "n/a"
        name = r["impl"] + (f", {r['micro_batch']} samples a forward" if r.get("micro_batch", 1) > 1 else "") + (f", batch {r['batch']}" if r["batch"] != ref["batch"] else "")
        print(f"| {name} | {r['step_s']:.3f} | {r['tokens_per_s']:.0f} | {ratio(r['tokens_per_s'], ref['tokens_per_s'])} | {mfu} "
              f"| {num(r['peak_allocated_gib'], '.2f')} | {ratio(r['peak_allocated_gib'], ref['peak_allocated_gib'])} | {num(r['peak_reserved_gib'], '.2f')} |")

if __name__ == "__main__":
    main()

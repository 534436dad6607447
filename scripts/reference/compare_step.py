#!/usr/bin/env python3
"""The first logged step of two runs of one job (e.g. CUDA bf16 and CPU f32): each loss part and the
gradient norm side by side, with their relative gaps. Exit 1 when any gap exceeds --rtol.

    python3 scripts/reference/compare_step.py RUN_A RUN_B [--rtol 2e-2] [--keys loss,logit,kl,embed,grad_norm]
"""
import argparse
import json
import pathlib
import sys


def first_step(run):
    for line in (pathlib.Path(run) / "metrics.jsonl").read_text().splitlines():
        m = json.loads(line)
        if m.get("step") == 1 and "loss" in m:
            return m
    sys.exit(f"{run}/metrics.jsonl: no line for step 1")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--rtol", type=float, default=2e-2)
    ap.add_argument("--keys", default="loss,logit,kl,embed,grad_norm")
    args = ap.parse_args()
    a, b = first_step(args.a), first_step(args.b)
    worst = 0.0
    print(f"{'step 1':12} {'A':>14} {'B':>14} {'rel gap':>10}")
    for k in args.keys.split(","):
        if k not in a or k not in b:
            sys.exit(f"step 1 lacks `{k}` in one of the runs")
        gap = abs(a[k] - b[k]) / max(abs(a[k]), 1e-12)
        worst = max(worst, gap)
        print(f"{k:12} {a[k]:14.6g} {b[k]:14.6g} {gap:10.2e}")
    print(f"largest relative gap {worst:.3e} (bound {args.rtol:g})")
    sys.exit(0 if worst <= args.rtol else 1)


if __name__ == "__main__":
    main()

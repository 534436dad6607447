#!/usr/bin/env python3
"""One logged step (the first by default) of two runs of one job (e.g. CUDA bf16 and CPU f32): each loss
part and the gradient norm side by side, with their relative gaps. Exit 1 when any gap exceeds --rtol.
A later step (--step) compares the updates too: its losses come after step - 1 optimizer steps.

    python3 scripts/reference/compare_step.py RUN_A RUN_B [--rtol 2e-2] [--step 1] [--keys loss,logit,kl,embed,grad_norm]
"""
import argparse
import json
import pathlib
import sys


def logged_step(run, step):
    for line in (pathlib.Path(run) / "metrics.jsonl").read_text().splitlines():
        m = json.loads(line)
        if m.get("step") == step and "loss" in m:
            return m
    sys.exit(f"{run}/metrics.jsonl: no line for step {step}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--rtol", type=float, default=2e-2)
    ap.add_argument("--step", type=int, default=1)
    ap.add_argument("--keys", default="loss,logit,kl,embed,grad_norm")
    args = ap.parse_args()
    a, b = logged_step(args.a, args.step), logged_step(args.b, args.step)
    worst = 0.0
    print(f"{'step ' + str(args.step):12} {'A':>14} {'B':>14} {'rel gap':>10}")
    for k in args.keys.split(","):
        if k not in a or k not in b:
            sys.exit(f"step {args.step} lacks `{k}` in one of the runs")
        gap = abs(a[k] - b[k]) / max(abs(a[k]), 1e-12)
        worst = max(worst, gap)
        print(f"{k:12} {a[k]:14.6g} {b[k]:14.6g} {gap:10.2e}")
    print(f"largest relative gap {worst:.3e} (bound {args.rtol:g})")
    sys.exit(0 if worst <= args.rtol else 1)


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""Two run folders of the same job (e.g. CPU and CUDA): the largest relative gap between their per-step
and held-out losses, and their summaries side by side. Exit 1 when the gap exceeds --max-gap or the
second run's held-out report got no better than before training.

    python3 scripts/reference/compare_runs.py RUN_A RUN_B [--max-gap 1e-2]
"""
import argparse
import json
import pathlib
import sys


def losses(run):
    out = {}
    for line in (pathlib.Path(run) / "metrics.jsonl").read_text().splitlines():
        m = json.loads(line)
        for key in ("loss", "eval_loss"):
            if key in m:
                out[(key, m["step"])] = m[key]
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--max-gap", type=float, default=1e-2)
    args = ap.parse_args()
    la, lb = losses(args.a), losses(args.b)
    if la.keys() != lb.keys():
        sys.exit(f"the runs logged other steps: {sorted(la.keys() ^ lb.keys())[:5]}")
    gap = max(abs(la[k] - lb[k]) / max(abs(la[k]), 1e-12) for k in la)
    sa, sb = (json.loads((pathlib.Path(r) / "summary.json").read_text()) for r in (args.a, args.b))
    for k in sorted(set(sa) | set(sb)):
        if k != "final":
            print(f"{k:24} {sa.get(k)!s:>24} {sb.get(k)!s:>24}")
    print(f"largest relative loss gap over {len(la)} logged losses: {gap:.3e} (bound {args.max_gap:g})")
    improved = sb.get("rfs_after", 0) > sb.get("rfs_before", 0) or sb.get("eval_loss", 1e9) < la.get(("loss", 1), 0)
    sys.exit(0 if gap <= args.max_gap and improved else 1)


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""Two `ogd bench` reports of the same step under different switches: their per-step losses (the
`losses` list, the same inputs and updates in both) within --rtol of each other; exit 1 otherwise.
    python3 scripts/reference/compare_losses.py REF.json OTHER.json [--rtol 1e-2]
"""
import argparse
import json
import sys


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("ref")
    ap.add_argument("other")
    ap.add_argument("--rtol", type=float, default=1e-2)
    a = ap.parse_args()
    ref, other = (json.load(open(p)) for p in (a.ref, a.other))
    x, y = ref.get("losses") or [ref["loss"]], other.get("losses") or [other["loss"]]
    n = min(len(x), len(y))
    if n == 0:
        sys.exit(f"no losses in {a.ref} or {a.other}")
    gaps = [(q - p) / max(abs(p), 1e-12) for p, q in zip(x[:n], y[:n])]
    worst = max(abs(g) for g in gaps)
    print(f"{other['impl']} against {ref['impl']}: {n} step losses within {worst:.2e} (rtol {a.rtol}); step by step "
          + " ".join(f"{g:+.2e}" for g in gaps))
    sys.exit(0 if worst <= a.rtol else 1)


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""Relative error ||a - b|| / ||b|| of the named tensors of two safetensors files; exit 1 above --rtol.

    python3 scripts/reference/compare_tensors.py GOT.safetensors WANT.safetensors last_hidden_state logits --rtol 1e-5
"""
import argparse
import sys

from safetensors.torch import load_file

ap = argparse.ArgumentParser()
ap.add_argument("got")
ap.add_argument("want")
ap.add_argument("names", nargs="+")
ap.add_argument("--rtol", type=float, default=1e-5)
a = ap.parse_args()
got, want = load_file(a.got), load_file(a.want)
bad = False
for n in a.names:
    g, w = got[n].double(), want[n].double()
    rel = ((g - w).norm() / w.norm()).item()
    ok = rel <= a.rtol and g.isfinite().all().item()
    bad |= not ok
    print(f"{n}: relative error {rel:.2e} ({'ok' if ok else 'ABOVE'} rtol {a.rtol:g})")
sys.exit(1 if bad else 0)

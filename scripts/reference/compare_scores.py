#!/usr/bin/env python3
"""Compare `ogd score` output with the official reference outputs (tests/fixtures/rfs_expected.json).

    python3 scripts/reference/compare_scores.py OGD_OUTPUT.json EXPECTED.json [--rtol 1e-12]
Exit status 1 when any case differs.
"""
import argparse
import json
import sys

ap = argparse.ArgumentParser()
ap.add_argument("got")
ap.add_argument("expected")
ap.add_argument("--rtol", type=float, default=1e-12)
a = ap.parse_args()
got = {c["id"]: c for c in json.load(open(a.got))["cases"]}
exp = json.load(open(a.expected))
worst, bad = 0.0, []
for e in exp:
    g = got.get(e["id"])
    if g is None:
        bad.append(f"{e['id']}: missing")
        continue
    rel = abs(g["rfs"] - e["rfs"]) / max(abs(e["rfs"]), 1e-300)
    worst = max(worst, rel)
    if rel > a.rtol or g["is_fully_within_trust_region"] != e["is_fully_within_trust_region"]:
        bad.append(f"{e['id']}: rfs {g['rfs']} vs {e['rfs']}, inside {g['is_fully_within_trust_region']} vs {e['is_fully_within_trust_region']}")
print(f"{len(exp)} cases, worst relative rfs difference {worst:.2e}, {len(bad)} mismatches")
for b in bad[:10]:
    print("  " + b)
sys.exit(1 if bad else 0)

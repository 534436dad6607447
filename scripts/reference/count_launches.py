#!/usr/bin/env python3
"""Count the kernel launches in the CSV of `ncu --profile-from-start off --csv ...` (one row per kernel
and metric; kernels are numbered by "ID"), e.g. over `ogd bench loss --profile-once 32`."""
import csv
import sys

text = open(sys.argv[1]).read().splitlines()
start = next((i for i, l in enumerate(text) if l.startswith('"ID"')), None)
if start is None:
    print("no kernels captured; ncu said:\n" + "\n".join(text[-30:]))
    sys.exit(1)
kernels = {}
for rec in csv.DictReader(text[start:]):
    if rec.get("ID", "").isdigit():
        kernels[rec["ID"]] = rec.get("Kernel Name", "?")
print(f"{len(kernels)} kernel launch(es) in the profiled range:")
for i, name in sorted(kernels.items(), key=lambda kv: int(kv[0])):
    print(f"  [{i}] {name[:110]}")

#!/usr/bin/env python3
"""A run's TensorBoard event files (<run>/tb/), read by TensorBoard's own loader, against its
metrics.jsonl: every number of every line (but step and time) is the scalar of that tag at that step
(as float32, what TensorBoard stores), each step once, and nothing else. Exit 1 on any difference.

    python3 scripts/reference/compare_tensorboard.py RUN
"""
import json
import pathlib
import sys

import numpy as np
from tensorboard.backend.event_processing import event_accumulator


def main():
    run = pathlib.Path(sys.argv[1])
    want = {}
    for line in (run / "metrics.jsonl").read_text().splitlines():
        m = json.loads(line)
        for k, v in m.items():
            if k in ("step", "time") or v is None or isinstance(v, (bool, str)):
                continue
            want.setdefault(k, []).append((m["step"], float(v)))
    acc = event_accumulator.EventAccumulator(str(run / "tb"), size_guidance={event_accumulator.SCALARS: 0})
    acc.Reload()
    got = {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}
    problems = []
    for tag in sorted(set(want) | set(got)):
        w, g = want.get(tag, []), got.get(tag, [])
        # float32 on TensorBoard's side: compare what it can hold.
        w32 = [(s, float(np.float32(v))) for s, v in w]
        if w32 != g:
            problems.append(f"{tag}: metrics.jsonl has {len(w)} points, TensorBoard {len(g)}; first differences: "
                            f"{[p for p in zip(w32, g) if p[0] != p[1]][:3] or (w32[len(g):] or g[len(w32):])[:3]}")
    points = sum(len(v) for v in got.values())
    if problems:
        sys.exit(f"{run}/tb differs from metrics.jsonl:\n  " + "\n  ".join(problems))
    print(f"{run}/tb: {len(got)} scalars, {points} points, equal to metrics.jsonl")


if __name__ == "__main__":
    main()

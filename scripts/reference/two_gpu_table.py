#!/usr/bin/env python3
"""Issue 16's table from what scripts/two-gpu.sh left in OUT: the distill and decoder steps on one GPU and
on two (loss at every step, tokens/s and its ratio, peak memory per GPU, the share of the step waiting
on NCCL), and the killed-rank runs (how fast the launcher ended, whether it named the rank, the resumed
runs' losses against the uninterrupted one). Prints markdown, writes OUT/two-gpu.md; exit 1 when a loss
is off by more than --tol or a kill was not handled as asked (the 1.8x speed-up is an aim, reported).

    python3 scripts/reference/two_gpu_table.py OUT [--tol 2e-2] [--card NAME]
"""
import argparse
import json
import pathlib
import sys


def rel_gap(a, b):
    if len(a) != len(b):
        return float("inf")
    return max((abs(x - y) / max(abs(y), 1e-12) for x, y in zip(a, b)), default=0.0)


def run_losses(run):
    path = pathlib.Path(run) / "metrics.jsonl"
    steps = {}
    for line in path.read_text().splitlines():
        m = json.loads(line)
        if "loss" in m:
            if m["step"] in steps:
                raise SystemExit(f"{path}: step {m['step']} logged twice")
            steps[m["step"]] = m["loss"]
    return steps


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--tol", type=float, default=2e-2)
    ap.add_argument("--card", default="?")
    a = ap.parse_args()
    out, ok, lines = pathlib.Path(a.out), True, []
    lines += [f"Card: {a.card}. Loss tolerance: {a.tol:g} relative.", "",
              "| stage | GPUs | step (s) | tokens/s | 2 GPUs / 1 | peak allocated per GPU (GiB) | NCCL wait share | loss gap to 1 GPU (every step) |",
              "|---|---|---|---|---|---|---|---|"]
    for stage in ("distill", "decoder"):
        try:
            one, two = (json.loads((out / f"{stage}-{n}.json").read_text()) for n in ("one", "two"))
        except FileNotFoundError as e:
            lines.append(f"| {stage} | - | not run: {e.filename} missing | | | | | |")
            ok = False
            continue
        gap = rel_gap(two["losses"], one["losses"])
        ok &= gap <= a.tol
        for n, r in (("1", one), ("2", two)):
            w = r.get("waits", {})
            nccl = w.get("layer_fetch_share", 0) + w.get("grad_reduce_share", 0)
            peaks = r.get("peak_allocated_gib_per_rank") or [r.get("peak_allocated_gib")]
            ratio = f"{two['tokens_per_s'] / one['tokens_per_s']:.2f}x (aim 1.8x)" if n == "2" else ""
            peak = ", ".join("-" if p is None else f"{p:.2f}" for p in peaks)
            lines.append(f"| {stage} (ZeRO-{r.get('zero_stage')}) | {n} | {r['step_s']:.3f} | {r['tokens_per_s']:.0f} | {ratio} | {peak} | {nccl:.1%} | {'' if n == '1' else f'{gap:.2e}'} |")
    lines += ["", "| stage | killed run | launcher's status | named rank 1 | run, start to end (s) | resumed on | loss gap to the uninterrupted run |", "|---|---|---|---|---|---|---|"]
    for stage in ("distill", "decoder"):
        p = out / f"kill-{stage}.json"
        if not p.exists():
            lines.append(f"| {stage} | not run | | | | | |")
            ok = False
            continue
        k = json.loads(p.read_text())
        runs = pathlib.Path(k["runs"])
        straight = run_losses(runs / "straight")
        for resume in ("two", "one"):
            r = k[resume]
            got = run_losses(runs / resume)
            # Each step logged once across the kill, and the uninterrupted run's steps.
            gap = rel_gap([got[s] for s in sorted(got)], [straight[s] for s in sorted(got)]) if got.keys() == straight.keys() else float("inf")
            handled = r["killed_status"] == 86 and r["named_rank_1"] and r["run_ms"] < 1000 * k["timeout_s"]
            ok &= handled and gap <= a.tol
            lines.append(f"| {stage} | {resume} | {r['killed_status']} | {r['named_rank_1']} | {r['run_ms'] / 1000:.1f} (limit {k['timeout_s']}) | {resume} rank{'s' if resume == 'two' else ''} | {gap:.2e} over {len(got)} steps |")
    text = "\n".join(lines)
    print(text)
    (out / "two-gpu.md").write_text(text + "\n")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()

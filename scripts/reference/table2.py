#!/usr/bin/env python3
"""The paper's Table 2 from decoder run folders trained on the same held-out frames: RFS, ADE@3s and
ADE (0-5 s) of each variant with the 95% bootstrap intervals over frames its summary.json holds, the paper's RFS beside it, and
for each ordering the paper claims, a paired bootstrap of the difference on the same frames: significant
when its 95% interval excludes 0. Standard library only; every resample from a fixed seed, so the same
runs give the same table to the last digit.

    python3 scripts/reference/table2.py RUNS_DIR [--json OUT.json]

RUNS_DIR holds the decoder runs by name (scripts/demo.sh and scripts/paper-small.sh write them):
decoder-direct, decoder-single-round, decoder-reflective, decoder (the distilled student's reasoning),
decoder-text-waypoints, and optionally decoder-vit (the ViT fine-tuned). Each summary.json has the
held-out frames' scores before and after training (`frames_after`) and the constant-velocity baseline's
(`frames_constant_velocity`).
"""
import argparse
import json
import pathlib
import random
import sys

# (run, label, the paper's RFS)
ROWS = (
    ("decoder-direct", "Direct Prediction (no reasoning)", 5.849),
    ("decoder-single-round", "single-round reasoning (teacher)", 6.536),
    ("decoder-reflective", "reflective reasoning (teacher)", 7.639),
    ("decoder", "distilled student's reasoning", 7.240),
    ("decoder-text-waypoints", "text-based waypoints (student's)", 5.690),
    ("decoder-vit", "fine-tuned ViT (student's)", 6.554),
)
# The paper's orderings: (better, worse, what it says).
CLAIMS = (
    ("decoder", "decoder-direct", "reasoning beats Direct Prediction"),
    ("decoder-reflective", "decoder-single-round", "reflective beats single-round reasoning"),
    ("decoder", "decoder-text-waypoints", "the GRU decoder beats text-based waypoints"),
    ("decoder", "decoder-vit", "a frozen ViT beats a fine-tuned one"),
    ("decoder-reflective", "decoder", "the teacher's reasoning is an upper bound for the student's"),
)
RESAMPLES = 2000
SEED = 20261221


def interval(values, rng):
    """95% percentile-bootstrap interval of the mean (of the paired differences)."""
    n = len(values)
    if n < 2:
        return None
    means = sorted(sum(values[int(rng.random() * n)] for _ in range(n)) / n for _ in range(RESAMPLES))
    return means[int(0.025 * RESAMPLES)], means[int(0.975 * RESAMPLES) - 1]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("runs")
    ap.add_argument("--json")
    a = ap.parse_args()
    runs = pathlib.Path(a.runs)
    summaries = {}
    for name, _, _ in ROWS:
        f = runs / name / "summary.json"
        if f.exists():
            summaries[name] = json.loads(f.read_text())
    if "decoder" not in summaries:
        sys.exit(f"{runs}: no decoder/summary.json (run scripts/demo.sh or scripts/paper-small.sh first)")
    frames = {}
    for name, s in summaries.items():
        if "frames_after" not in s:
            sys.exit(f"{runs / name}/summary.json has no frames_after: trained by an ogd before per-frame held-out scores")
        frames[name] = {f["frame"]: f for f in s["frames_after"]}
    frames["constant velocity"] = {f["frame"]: f for f in summaries["decoder"]["frames_constant_velocity"]}
    held_out = sorted(frames["decoder"])
    for name, f in frames.items():
        if sorted(f) != held_out:
            sys.exit(f"{name}: held-out frames differ from decoder's: the runs did not share data and split")

    rng = random.Random(SEED)
    out = {"held_out_frames": len(held_out), "resamples": RESAMPLES, "rows": [], "claims": []}
    head = f"{'variant (held-out frames: %d)' % len(held_out):40} {'RFS':>6} {'95% interval':>14} {'ADE@3s':>7} {'ADE':>7} {'95% interval':>14} {'paper RFS':>9}"
    print(head)
    for name, label, paper in (("constant velocity", "constant velocity (baseline)", None),) + ROWS:
        if name not in frames:
            continue
        f = [frames[name][k] for k in held_out]
        rfs = [x["rfs"] for x in f if x["rfs"] is not None]
        ade = [x["ade"] for x in f if x["ade"] is not None]
        ade3 = [x["ade_3s"] for x in f if x["ade_3s"] is not None]
        mean = lambda v: sum(v) / len(v) if v else float("nan")
        # Each row's intervals are ogd's own (summary.json's, `bootstrap_ci95` in trainer/src/train/decoder.rs);
        # only the paired differences below need the frames.
        s = summaries["decoder"] if name == "constant velocity" else summaries[name]
        suffix = "_constant_velocity" if name == "constant velocity" else "_after"
        ri, ai = s.get(f"rfs_ci95{suffix}"), s.get(f"ade_ci95{suffix}")
        fmt = lambda i: f"[{i[0]:.2f}, {i[1]:.2f}]" if i else "-"
        extra = ""
        if "parsed_fraction_after" in s:
            extra = f"  ({s['parsed_fraction_after']:.0%} of frames' text parsed)"
        print(f"{label:40} {mean(rfs):6.2f} {fmt(ri):>14} {mean(ade3):7.2f} {mean(ade):7.2f} {fmt(ai):>14} {f'{paper:.3f}' if paper else '':>9}{extra}")
        out["rows"].append({"run": name, "label": label, "rfs": mean(rfs), "rfs_ci95": ri, "ade_3s": mean(ade3), "ade": mean(ade), "ade_ci95": ai, "paper_rfs": paper})

    print("\nThe paper's orderings here (paired bootstrap of the RFS difference over the same frames):")
    for better, worse, what in CLAIMS:
        if better not in frames or worse not in frames:
            continue
        d = [frames[better][k]["rfs"] - frames[worse][k]["rfs"] for k in held_out if frames[better][k]["rfs"] is not None and frames[worse][k]["rfs"] is not None]
        lo, hi = interval(d, rng)
        m = sum(d) / len(d)
        verdict = "holds, significant" if lo > 0 else "reversed, significant" if hi < 0 else "not significant at this size"
        print(f"  {what}: {m:+.2f} RFS [{lo:+.2f}, {hi:+.2f}]: {verdict}")
        out["claims"].append({"claim": what, "better": better, "worse": worse, "difference": m, "ci95": [lo, hi], "verdict": verdict})
    if a.json:
        pathlib.Path(a.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()

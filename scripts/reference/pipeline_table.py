#!/usr/bin/env python3
"""The table of scripts/gpu-pipeline.sh (docs/benchmarks.md "The pipeline at real shapes"): per stage its
wall time, throughput, peak GPU memory and busy share; distill's tokens/s, what its checkpoints cost
(size, the time training was blocked against the run's), and the SIGKILLed-and-resumed run against the
uninterrupted one (per-step losses, the final adapter). Exit 1 when the resumed run's losses differ from
the uninterrupted run's by more than --loss-tol (0 on the CPU: bit-identical; bf16 kernels on a GPU may
not be deterministic) or the adapters by more than --adapter-tol.

    python3 scripts/reference/pipeline_table.py PIPELINE_DIR OUT_DIR [--device cuda|cpu]
"""
import argparse
import json
import pathlib
import statistics
import sys


def lines(p):
    p = pathlib.Path(p)
    return [json.loads(l) for l in p.read_text().splitlines() if l.strip()] if p.exists() else []


def du(p):
    p = pathlib.Path(p)
    if p.is_file():
        return p.stat().st_size
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file()) if p.exists() else 0


def train_losses(run):
    return {m["step"]: m["loss"] for m in lines(pathlib.Path(run) / "metrics.jsonl") if "loss" in m}


def log_field(run, field):
    out = []
    for l in lines(pathlib.Path(run) / "log.jsonl"):
        v = l.get("fields", {}).get(field)
        if v is not None:
            out.append(float(v))
    return out


def adapter_gap(a, b):
    from safetensors.torch import load_file
    ta, tb = load_file(str(a)), load_file(str(b))
    worst = 0.0
    for k in ta:
        x, y = ta[k].float(), tb[k].float()
        worst = max(worst, ((x - y).norm() / max(y.norm(), 1e-30)).item())
    return worst, set(ta) == set(tb)


def distill_rate(run, out, median):
    """The distill run's median step: loss tokens/s, whole-sequence tokens/s, and that against
    `ogd bench distill` on the same card when the pipeline ran it (out/bench-distill.json)."""
    loss = median(run, "tokens_per_s")
    if not loss:
        return ""
    text = f"{loss:.0f} loss tokens/s"
    seq = median(run, "seq_tokens_per_s")
    if seq:
        text += f", {seq:.0f} sequence tokens/s"
        bench = pathlib.Path(out) / "bench-distill.json"
        if bench.exists():
            b = json.loads(bench.read_text())
            how = ", deterministic" if b.get("deterministic") else ""
            text += f" = {100 * seq / b['tokens_per_s']:.0f}% of `ogd bench distill`'s {b['tokens_per_s']:.0f} tokens/s (seq {b['seq']}, the job's settings, attention {b.get('attention', '?')}{how})"
    text += " (median step)"
    wait, step = median(run, "load_wait_s"), median(run, "step_s")
    if wait is not None and step:
        text += f"; it waited {1e3 * wait:.0f} ms of its {1e3 * step:.0f} ms for the loader"
    return text


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dir")
    ap.add_argument("out")
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--loss-tol", type=float)
    ap.add_argument("--adapter-tol", type=float)
    a = ap.parse_args()
    d, out = pathlib.Path(a.dir), pathlib.Path(a.out)
    cpu = a.device == "cpu"
    loss_tol = a.loss_tol if a.loss_tol is not None else (0.0 if cpu else 2e-2)
    adapter_tol = a.adapter_tol if a.adapter_tol is not None else (0.0 if cpu else 2e-2)
    stages = {s["stage"]: s for s in lines(out / "stages.jsonl")}
    frames = len(lines(d / "reasoning.jsonl"))
    runs = d / "runs"
    straight, killed, decoder = runs / "straight", runs / "killed", runs / "decoder"

    def median(run, key, skip=1):
        v = [m[key] for m in lines(run / "metrics.jsonl") if key in m and m.get(key) is not None][skip:]
        return statistics.median(v) if v else None

    manifest = d / "teacher-cache/manifest.json"
    cache = json.loads(manifest.read_text()) if manifest.exists() else None
    cache_samples = sum(len(s["samples"]) for s in cache["shards"]) if cache else 0
    cache_tokens = sum(s["tokens"] for s in cache["shards"]) if cache else 0
    cache_bytes = sum(s["bytes"] for s in cache["shards"]) if cache else 0
    throughput = {
        "frames": f"{frames / stages['frames']['wall_s']:.1f} frames/s" if "frames" in stages else "",
        "reasoning": f"{frames / stages['reasoning']['wall_s']:.1f} frames/s" if "reasoning" in stages else "",
        "cache-teacher": f"{cache_samples / stages['cache-teacher']['wall_s']:.2f} frames/s; {cache_bytes / max(cache_samples, 1) / 1e6:.2f} MB/frame, {cache_tokens / max(cache_samples, 1):.0f} tokens/frame" if "cache-teacher" in stages else "",
        "distill": distill_rate(straight, out, median),
        "reason": f"{len(lines(d / 'student-reasoning.jsonl')) / stages['reason']['wall_s']:.2f} frames/s" if "reason" in stages else "",
        "train-decoder": f"{median(decoder, 'frames_per_s'):.1f} frames/s (median step)" if median(decoder, "frames_per_s") else "",
        "predict": f"{frames / stages['predict']['wall_s']:.1f} frames/s" if "predict" in stages else "",
    }
    peak = {"distill": median(straight, "peak_gib", 0), "train-decoder": median(decoder, "peak_gib", 0)}
    print(f"device: {a.device}; {frames} frames\n")
    print("| stage | wall (s) | throughput | peak GPU memory | GPU busy |")
    print("|---|---|---|---|---|")
    for name, s in stages.items():
        mem = f"{s['gpu_mem_peak_mib'] / 1024:.1f} GiB used (nvidia-smi)" if "gpu_mem_peak_mib" in s else "-"
        if peak.get(name):
            mem += f"; {peak[name]:.2f} GiB allocated (step)"
        busy = f"{100 * s['gpu_busy']:.0f}%" if "gpu_busy" in s else "-"
        print(f"| {name} | {s['wall_s']:.1f} | {throughput.get(name, '')} | {mem} | {busy} |")

    # Checkpoints: what training waited for, against the run's time; size of one.
    blocked = log_field(straight, "blocked_s")
    written = log_field(straight, "write_s")
    ckpts = sorted((straight / "checkpoints").glob("step-*"))
    size = du(ckpts[-1]) if ckpts else 0
    wall = stages.get("distill", {}).get("wall_s")
    print()
    if blocked and wall:
        print(f"checkpoints of the distill run: {len(blocked)} saved, {size / 1e6:.1f} MB each (adapter + optimizer state + data position), "
              f"training blocked {sum(blocked):.3f} s in all ({100 * sum(blocked) / wall:.2f}% of the run's {wall:.1f} s), "
              f"written in {statistics.median(written) if written else float('nan'):.3f} s each behind the steps")

    # The SIGKILLed run against the uninterrupted one (unless OGD_PIPELINE_UNTIL stopped before it).
    if "distill-killed" not in stages:
        print("killed and resumed: not run (the pipeline stopped before it)")
        return
    ls, lk = train_losses(straight), train_losses(killed)
    common = sorted(set(ls) & set(lk))
    gaps = [abs(ls[k] - lk[k]) / max(abs(ls[k]), 1e-30) for k in common]
    same = sum(ls[k] == lk[k] for k in common)
    print(f"killed and resumed: {len(common)} steps of {len(ls)} compared, {same} bit-identical, largest relative loss gap {max(gaps) if gaps else float('nan'):.3e}")
    ok = bool(common) and len(common) == len(ls) and max(gaps) <= loss_tol
    fa, fb = straight / "final/adapter/adapter_model.safetensors", killed / "final/adapter/adapter_model.safetensors"
    if fa.exists() and fb.exists():
        gap, keys = adapter_gap(fa, fb)
        print(f"final adapters: largest relative gap {gap:.3e}, same tensors: {keys}")
        ok = ok and keys and gap <= adapter_tol
    else:
        print("final adapters: missing")
        ok = False
    scores = d / "predictions/scores.json"
    if scores.exists():
        s = json.loads(scores.read_text())
        print(f"predict: RFS {s.get('rfs')}, ADE {s.get('ade')} over {s.get('frames')} frames; submission {du(d / 'predictions/submission.binproto')} bytes")
    if not ok:
        print(f"FAILED: the resumed run is not the uninterrupted one (loss tolerance {loss_tol}, adapter tolerance {adapter_tol})")
        sys.exit(1)


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""Where a profiled step's GPU time goes, kernel by kernel: the CSV of `ncu --profile-from-start off
--csv --metrics gpu__time_duration.sum ...` (one row per kernel launch) over `ogd bench distill|model|
decoder --profile-step` or `ogd bench generate --profile-step`, summed by kernel (the name up to its
template arguments) and by family (GEMM, attention, elementwise, reduction, copy, ours), as markdown.

    python3 scripts/reference/kernel_table.py ncu.csv [--top 25] [--json out.json]

Unlike the benches' phase tables, nothing is synchronised between kernels here: these are the kernels'
own durations (serialised by the profiler, so gaps between launches are not in them)."""
import argparse
import csv
import json
import re
import sys

UNITS = {"nsecond": 1e-6, "usecond": 1e-3, "msecond": 1.0, "second": 1e3}
BYTES = {"byte": 1.0, "Kbyte": 1e3, "Mbyte": 1e6, "Gbyte": 1e9, "Tbyte": 1e12}
FAMILIES = [  # (family, pattern over the kernel's name), first match wins
    ("attention", r"flash|fmha|attention|sdpa|mem_eff|cudnn.*(attn|mha)"),
    ("gemm", r"gemm|gemv|xmma|cutlass|sm\d+_|cublas|matmul|splitk"),
    ("ours", r"worst_axis|keyed_|rfs_|ogd_"),
    ("reduction", r"reduce|norm|softmax|argmax|sum_|mean|cumsum|scan"),
    ("copy", r"copy|memcpy|memset|cat|index|gather|scatter|fill"),
    ("elementwise", r"elementwise|vectorized|unrolled|pointwise|kernel"),
]


def short(name):
    """The kernel's name, its parameter list dropped and template arguments kept to one level (what
    tells cuBLAS's and the elementwise kernels apart): `a::k<4, Functor_add<…>>`."""
    name = re.sub(r"^void ", "", name.strip()).replace("(anonymous namespace)::", "")
    depth, out = 0, []
    for ch in name:
        if ch == "(" and depth == 0:
            break
        if ch == "<":
            depth += 1
            if depth == 2:
                out.append("<…")
                continue
        elif ch == ">":
            depth = max(0, depth - 1)
            if depth == 1:
                out.append(">")
                continue
        if depth <= 1:
            out.append(ch)
    return "".join(out).strip()[:100] or name[:100]


def family(name):
    low = name.lower()
    return next((f for f, pat in FAMILIES if re.search(pat, low)), "other")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("csv")
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--json")
    a = ap.parse_args()
    text = open(a.csv, errors="replace").read().splitlines()
    start = next((i for i, l in enumerate(text) if l.startswith('"ID"')), None)
    if start is None:
        print("no kernels captured; ncu said:\n" + "\n".join(text[-30:]))
        return 1
    # With `--metrics gpu__time_duration.sum,dram__bytes.sum` (profile-generate) each kernel's DRAM
    # bytes too: the table then gives each kernel's achieved bandwidth.
    launches, dram = {}, {}
    for rec in csv.DictReader(text[start:]):
        if not rec.get("ID", "").isdigit():
            continue
        try:
            value = float(rec["Metric Value"].replace(",", ""))
        except (ValueError, KeyError):
            continue
        if rec.get("Metric Name") == "gpu__time_duration.sum":
            launches[rec["ID"]] = (rec.get("Kernel Name", "?"), value * UNITS.get(rec.get("Metric Unit", "nsecond"), 1e-6))
        elif rec.get("Metric Name") == "dram__bytes.sum":
            dram[rec["ID"]] = value * BYTES.get(rec.get("Metric Unit", "byte"), 1.0)
    if not launches:
        print("no gpu__time_duration.sum rows in " + a.csv)
        return 1
    total = sum(ms for _, ms in launches.values())
    by_kernel, by_family, bytes_of = {}, {}, {}
    for id_, (name, ms) in launches.items():
        k = short(name)
        n, t = by_kernel.get(k, (0, 0.0))
        by_kernel[k] = (n + 1, t + ms)
        bytes_of[k] = bytes_of.get(k, 0.0) + dram.get(id_, 0.0)
        f = family(name)
        n, t = by_family.get(f, (0, 0.0))
        by_family[f] = (n + 1, t + ms)
    moved = sum(dram.values())
    print(f"{len(launches)} kernel launches, {total:.3f} ms of GPU time in the profiled range"
          + (f", {moved / 1e9:.3f} GB from DRAM ({moved / 1e6 / total:.0f} GB/s over the kernels' time)" if dram else "") + "\n")
    print("| family | launches | ms | share |")
    print("|---|---|---|---|")
    for f, (n, t) in sorted(by_family.items(), key=lambda kv: -kv[1][1]):
        print(f"| {f} | {n} | {t:.3f} | {100 * t / total:.1f}% |")
    extra = " GB | GB/s |" if dram else ""
    print(f"\n| kernel (top {a.top} by time) | family | launches | ms | mean us | share |{extra}")
    print("|---|---|---|---|---|---|" + ("---|---|" if dram else ""))
    rows = sorted(by_kernel.items(), key=lambda kv: -kv[1][1])
    for k, (n, t) in rows[: a.top]:
        cols = f" {bytes_of[k] / 1e9:.3f} | {bytes_of[k] / 1e6 / t:.0f} |" if dram else ""
        print(f"| `{k}` | {family(k)} | {n} | {t:.3f} | {1e3 * t / n:.1f} | {100 * t / total:.1f}% |{cols}")
    if a.json:
        json.dump({"launches": len(launches), "total_ms": total, "dram_bytes": moved if dram else None,
                   "families": {f: {"launches": n, "ms": t} for f, (n, t) in by_family.items()},
                   "kernels": [{"kernel": k, "family": family(k), "launches": n, "ms": t, "dram_bytes": bytes_of[k] if dram else None} for k, (n, t) in rows]},
                  open(a.json, "w"), indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())

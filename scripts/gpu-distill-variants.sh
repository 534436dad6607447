#!/usr/bin/env bash
# Where the pipeline's distill run loses to `ogd bench distill` (issue 37): the run at the pipeline's
# shapes (jobs/pipeline-gpu/distill.toml, samples of many lengths, LoRA dropout 0.05, 2 accumulated)
# under each attention backend (`run.attention`), deterministic or not, with and without dropout, each
# with `run.phases` (its steps broken down, phases.json); beside it the bench under the same switches
# and the bench with the run's job file. One table at the end: median step, tokens/s, the bench's.
#
#   OGD_BIN=.carry/ogd scripts/gpu-distill-variants.sh     (on the GPU machine; $OUT keeps the results)
#
# The models and the teacher cache come from `OGD_PIPELINE_UNTIL=cache-teacher scripts/gpu-pipeline.sh`
# unless $OGD_PIPELINE_DIR already has them. OGD_DISTILL_VARIANTS="attention:deterministic:dropout ..."
# and OGD_BENCH_VARIANTS="attention:deterministic ..." choose the rows.
set -uo pipefail
b=${OGD_BIN:-.carry/ogd}
OUT=${OUT:-/tmp/ogd-distill-variants}
d=${OGD_PIPELINE_DIR:-/tmp/pipe}
steps=${OGD_VARIANT_STEPS:-12}
mkdir -p "$OUT"
source "$(dirname "$0")/gpu-env.sh"
if [ ! -d "$d/teacher-cache" ]; then
  echo "== the pipeline's frames, models and teacher cache into $d"
  OGD_PIPELINE_DIR=$d OGD_PIPELINE_UNTIL=cache-teacher OUT=$OUT/pipeline scripts/gpu-pipeline.sh > "$OUT/pipeline.log" 2>&1
  [ -d "$d/teacher-cache" ] || { tail -30 "$OUT/pipeline.log"; exit 1; }
fi
cfg=jobs/pipeline-gpu/distill.toml
sets=(--set "run.out_dir=$d/runs" --set "data.reasoning=$d/reasoning.jsonl" --set "distill.cache=$d/teacher-cache"
  --set "model.student=$d/student" --set "model.teacher=$d/teacher" --set distill.save_every=0 --set distill.eval_every=0
  --set "schedule.max_steps=$steps" --set run.phases=3)
for v in ${OGD_DISTILL_VARIANTS:-auto:false:0.05 all:false:0.05 flash:false:0.05 cudnn:false:0.05 auto:true:0.05 auto:false:0}; do
  IFS=: read -r att det drop <<< "$v"
  name=run-$att-$det-$drop
  "$b" distill --config $cfg "${sets[@]}" --set run.name=$name --set run.attention=$att --set run.deterministic=$det --set lora.dropout=$drop > "$OUT/$name.log" 2>&1
  echo "$name rc=$?"
  cp "$d/runs/$name/metrics.jsonl" "$OUT/$name.metrics.jsonl" 2>/dev/null
  cp "$d/runs/$name/phases.json" "$OUT/$name.phases.json" 2>/dev/null
done
for v in ${OGD_BENCH_VARIANTS:-auto:false all:false flash:false cudnn:false auto:true}; do
  IFS=: read -r att det <<< "$v"
  flag=(); [ "$det" = true ] && flag=(--deterministic)
  "$b" bench distill --attention "$att" "${flag[@]}" --json "$OUT/bench-$att-$det.json" > "$OUT/bench-$att-$det.log" 2>&1
  echo "bench-$att-$det rc=$?"
done
"$b" bench distill --config $cfg --phases 2 --json "$OUT/bench-job.json" > "$OUT/bench-job.log" 2>&1
echo "bench-job rc=$?"
python3 - "$OUT" "$steps" <<'PY' | tee "$OUT/variants.md"
import json, pathlib, statistics, sys
out, steps = pathlib.Path(sys.argv[1]), int(sys.argv[2])
print("| distill run (attention, deterministic, dropout) | median step (s) | sequence tokens/s | phased step (ms) |")
print("|---|---|---|---|")
for m in sorted(out.glob("run-*.metrics.jsonl")):
    rows = [json.loads(l) for l in m.read_text().splitlines() if '"step_s"' in l]
    # Steps 2-4 are phased (slower), step 1 warms up: the median of the rest.
    rest = [r for r in rows if r["step"] > 4] or rows
    if not rest:
        print(f"| {m.name[4:-14]} | failed (its log) | | |")
        continue
    ph = m.with_name(m.name.replace(".metrics.jsonl", ".phases.json"))
    phased = json.loads(ph.read_text())["phased_step_ms"] if ph.exists() else float("nan")
    print(f"| {m.name[4:-14]} | {statistics.median(r['step_s'] for r in rest):.3f} | {statistics.median(r.get('seq_tokens_per_s', 0) for r in rest):.0f} | {phased:.0f} |")
print()
print("| bench | step (s) | tokens/s | MFU | seq |")
print("|---|---|---|---|---|")
for j in sorted(out.glob("bench-*.json")):
    r = json.loads(j.read_text())
    print(f"| {j.stem} ({r['impl']}) | {r['step_s']:.3f} | {r['tokens_per_s']:.0f} | {100 * (r.get('mfu') or 0):.1f}% | {r['seq']} |")
PY

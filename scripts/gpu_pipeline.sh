#!/usr/bin/env bash
# One GPU-machine session of the whole pipeline on a posed COLMAP scene: rasterizer parity, ns-train,
# map report, landmarks, localization. Logs and JSON go to $OUT (default ./gpu_out).
#   bash scripts/gpu_pipeline.sh .data/fox2 20000 --scene-units
# Needs the wheels of scripts/device_env.sh in .whl and .whlx.
set -uo pipefail
DATA=$1; STEPS=${2:-30000}; shift 2; LOC_ARGS=("$@")
OUT=${OUT:-gpu_out}; mkdir -p "$OUT"
stamp() { echo "$(date +%s) $*" | tee -a "$OUT/steps.log"; }
source scripts/device_env.sh .whl .whlx || exit 1
stamp start
LOG="$OUT/log.txt"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv >> "$OUT/steps.log"
python3 -c "from gsplat.cuda._backend import _C" >> "$LOG" 2>&1
stamp gsplat_built
if [ -z "${SKIP_PARITY:-}" ]; then
  python3 scripts/gpu_parity.py --out "$OUT/parity.json" >> "$LOG" 2>&1 || stamp parity_failed
  stamp parity_done
fi
nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits -lms 250 > "$OUT/mem_train.csv" &
MEM=$!
ns-train ulfloc --vis tensorboard --viewer.quit-on-train-completion True --output-dir /tmp/runs \
  --max-num-iterations "$STEPS" --steps-per-eval-all-images 1000000 --steps-per-eval-image 1000000 \
  --steps-per-eval-batch 0 --steps-per-save "$STEPS" \
  posed-colmap-data --data "$DATA" --cache-dir /tmp/cache > /tmp/train.log 2>&1
tail -25 /tmp/train.log >> "$LOG"
kill $MEM
stamp trained
CFG=$(ls /tmp/runs/*/ulfloc/*/config.yml | head -1)
python3 scripts/map_report.py "$CFG" --out "$OUT/map.json" >> "$LOG" 2>&1
stamp reported
nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits -lms 250 > "$OUT/mem_loc.csv" &
MEM=$!
python3 -m ulfloc_ns.scripts.localize build-landmarks --load-config "$CFG" >> "$LOG" 2>&1
stamp landmarks_built
python3 -m ulfloc_ns.scripts.localize localize --load-config "$CFG" --output-dir "$OUT/loc" "${LOC_ARGS[@]}" >> "$LOG" 2>&1
kill $MEM
stamp localized
rm -f "$OUT/loc/results.jsonl" "$OUT/loc/poses.txt"
cat "$OUT/map.json" "$OUT/loc/summary.json" 2>/dev/null; tail -20 "$LOG"

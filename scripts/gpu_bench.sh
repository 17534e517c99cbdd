#!/usr/bin/env bash
# The GPU benchmark session of docs/benchmarks.md as one detached job, so that it outlives one device
# call (each call then only waits and copies .bench/*/bench.json out):
#   source scripts/device_env.sh .whl .whlx && mkdir -p .bench && setsid nohup bash scripts/gpu_bench.sh > .bench/job.log 2>&1 &
# scripts/benchmark.py on fox (x2: .data/fox2), landmark building on 1M ground-truth Gaussians x 100 views
# at 640x480 (scripts/benchmark_landmarks.py), then benchmark.py on two Strecha scenes (x2, every-4th split).
# Every step resumes from what .bench already holds; .bench/DONE marks the end.
set -u
stamp() { echo "$(date +%s) $*" >> .bench/steps.log; }
stamp start "$(nvidia-smi --query-gpu=name --format=csv,noheader)"
STAGES=(--stages train landmarks localize consistency)
python3 scripts/benchmark.py --out .bench/fox --steps "${FOX_STEPS:-30000}" --scene-units "${STAGES[@]}" \
  posed-colmap-data --data .data/fox2 --cache-dir .bench/cache-fox
stamp fox
[ -f .bench/lm_bench.json ] || python3 scripts/benchmark_landmarks.py --spacing 0.0087 --views 100 --width 640 \
  --out .bench/lm_bench.json
stamp landmark_benchmark
for s in Herz-Jesus-P25 castle-P30; do
  python3 scripts/benchmark.py --out ".bench/$s" --steps "${STRECHA_STEPS:-7000}" --thresholds outdoor "${STAGES[@]}" \
    posed-colmap-data --data ".data/$s" --test-list splits/test_every4.txt --cache-dir ".bench/cache-$s"
  stamp "$s"
done
touch .bench/DONE

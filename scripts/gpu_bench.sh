#!/usr/bin/env bash
# The GPU benchmark session of docs/benchmarks.md as one detached job, so that it outlives one device
# call (each call then only waits and copies the results out: scripts/gpu_poll.sh does both).
# 0. scripts/gpu_parity.py (our torch rasterizer against gsplat's kernels, seconds), then the ops, syncs
#    and waits of 50 ulfloc training iterations on fox x2 (scripts/op_counts.py, at most about 3 minutes);
# 1. #15's targets, first because a call may be the last the device budget allows: scripts/benchmark.py
#    trains fox (x2: .data/fox2) for 30k iterations (the target: <= 5 minutes) and localizes with the method
#    (ns-localize defaults), breaks one localizing process's peak GPU memory down (scripts/memory_profile.py), then measures the
#    pipelined loop's queries/s on that map (0/1/3 render-and-match rounds with the other defaults, and the
#    paper's pipeline, each x 1/4/16 workers, with and without a CUDA stream per worker; peak memory, GPU
#    busy fraction) and stock splatfacto's training speed beside ulfloc's and ulfloc's in splatfacto's
#    classic rasterize mode (3,000 iterations each, then 300 of each under cProfile), the ops, host syncs
#    and their waits of 8 fox queries (scripts/op_counts.py), and a fox map in the classic mode localized
#    with the defaults;
# 2. `ns-localize demo` on the GPU (3,000 steps); 3. on fox and on the real 7-Scenes redkitchen subset
#    (.data/redkitchen, from scripts/slim_7scenes.py): the method, the same without the reference-view
#    refinement, the fast path (only that stage after the coarse pose) and the paper's pipeline, then the
#    other variants on both maps; 4. landmark building on 1M ground-truth Gaussians x 100 views at 640x480
#    (scripts/benchmark_landmarks.py); 5. two Strecha scenes (x2, every-4th split) when they were carried.
#    The pycolmap peers run on the CPU machine (`--stages peer`, same data and splits). Every step resumes
#    from what .bench already holds; .bench/DONE marks the end.
set -u
stamp() { echo "$(date +%s) $*" >> .bench/steps.log; }
# One localizing process's GPU memory at its peak, and the matching's block sizes (scripts/memory_profile.py)
memory_profile() {
  [ -f .bench/memory.json ] || python3 scripts/memory_profile.py --config "$(ls "$1"/runs/ulfloc/ulfloc/*/config.yml | head -1)" \
    --landmarks "$1/landmarks/kc-gwff.pt" --out .bench/memory.json > .bench/memory.log 2>&1
  stamp memory
}
stamp start "$(nvidia-smi --query-gpu=name --format=csv,noheader)"
if [ "${BENCH:-full}" = quick ]; then  # a device budget of minutes: #15's pipelined loop on a small fox map
  python3 scripts/benchmark.py --variants ulfloc --stages train landmarks throughput --throughput-rounds 1 \
    --throughput-workers 4 16 --throughput-queries 32 --no-throughput-paper --throughput-processes 4 --out .bench/quick \
    --steps "${FOX_STEPS:-1000}" --scene-units posed-colmap-data --data .data/fox2 --cache-dir .bench/cache-quick
  stamp quick
  memory_profile .bench/quick
  python3 scripts/op_counts.py localize --config "$(ls .bench/quick/runs/ulfloc/ulfloc/*/config.yml | head -1)" \
    --landmarks .bench/quick/landmarks/kc-gwff.pt --out .bench/localize_ops.json > .bench/localize_ops.log 2>&1
  python3 scripts/op_counts.py train --data .data/fox2 --warmup-steps 120 --steps 50 --out .bench/train_ops.json \
    --runs .bench/ops-runs > .bench/train_ops.log 2>&1
  stamp op_counts
  touch .bench/DONE
  exit
fi
[ -f .bench/parity.json ] || python3 scripts/gpu_parity.py --out .bench/parity.json > .bench/parity.log 2>&1
stamp parity
# Where a training step's CPU time goes (ops, syncs and the CPU's waits; session 34: under 200 s): before the 30k
# run, whose 5-minute target it explains, in case the budget ends inside it
[ -f .bench/train_ops.json ] || python3 scripts/op_counts.py train --data .data/fox2 --warmup-steps 120 --steps 50 \
  --out .bench/train_ops.json --runs .bench/ops-runs > .bench/train_ops.log 2>&1
stamp train_ops
STAGES=(--stages train landmarks localize)
FOX=(--out .bench/fox --steps "${FOX_STEPS:-30000}" --scene-units posed-colmap-data --data .data/fox2
     --cache-dir .bench/cache-fox)
KITCHEN=(--out .bench/redkitchen --steps "${KITCHEN_STEPS:-15000}" sevenscenes-data --data .data/redkitchen
         --seed-stride 1 --cache-dir .bench/cache-redkitchen)
# #15's targets first (a call may be the last one the budget allows): the fox map with the method,
# the pipelined loop's queries/s on it, and the training comparison; then the rest.
python3 scripts/benchmark.py --variants ulfloc "${STAGES[@]}" "${FOX[@]}"
stamp fox_ulfloc
memory_profile .bench/fox
python3 scripts/benchmark.py --stages throughput "${FOX[@]}"
stamp fox_throughput
python3 scripts/benchmark.py --stages train-speed "${FOX[@]}"
stamp train_speed
[ -f .bench/localize_ops.json ] || python3 scripts/op_counts.py localize --config \
  "$(ls .bench/fox/runs/ulfloc/ulfloc/*/config.yml | head -1)" --landmarks .bench/fox/landmarks/kc-gwff.pt \
  --out .bench/localize_ops.json > .bench/localize_ops.log 2>&1
stamp op_counts
# splatfacto's classic rasterize mode trains 8-12 % faster (session 34): does it localize as well?
python3 scripts/benchmark.py --variants ulfloc "${STAGES[@]}" --rasterize-mode classic --out .bench/fox-classic \
  --steps "${FOX_STEPS:-30000}" --scene-units posed-colmap-data --data .data/fox2 --cache-dir .bench/cache-fox
stamp fox_classic
[ -f .bench/demo/localization/summary.json ] || python3 -m ulfloc_ns.scripts.localize demo \
  --output-dir .bench/demo > .bench/demo.log 2>&1
stamp demo
python3 scripts/benchmark.py --variants ulfloc no-references coarse-references paper "${STAGES[@]}" "${FOX[@]}"
stamp fox
python3 scripts/benchmark.py --variants ulfloc no-references coarse-references paper "${STAGES[@]}" "${KITCHEN[@]}"
stamp redkitchen
python3 scripts/benchmark.py --stages landmarks localize consistency "${FOX[@]}"
stamp fox_ablations
python3 scripts/benchmark.py --stages landmarks localize consistency "${KITCHEN[@]}"
stamp redkitchen_ablations
[ -f .bench/lm_bench.json ] || python3 scripts/benchmark_landmarks.py --spacing 0.0087 --views 100 --width 640 \
  --out .bench/lm_bench.json
stamp landmark_benchmark
for s in Herz-Jesus-P25 castle-P30; do
  [ -d ".data/$s" ] || continue
  python3 scripts/benchmark.py --out ".bench/$s" --steps "${STRECHA_STEPS:-7000}" --thresholds outdoor "${STAGES[@]}" \
    posed-colmap-data --data ".data/$s" --test-list splits/test_every4.txt --cache-dir ".bench/cache-$s"
  stamp "$s"
done
touch .bench/DONE

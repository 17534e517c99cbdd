#!/usr/bin/env bash
# One device call of the GPU benchmark session: set up the machine (scripts/device_env.sh), start
# scripts/gpu_bench.sh detached unless it already runs, wait up to $1 seconds (default 540) for it, then
# copy the results and logs into $OUT. Call it again, on the same warm machine, until .bench/DONE exists.
#   run(command="bash scripts/gpu_poll.sh 540", carry=[".whl", ".data/fox2", ".data/redkitchen"])
# With a few minutes of device time left, BENCH=quick runs only #15's pipelined loop on a small fox map
# (scripts/gpu_bench.sh): run(command="BENCH=quick bash scripts/gpu_poll.sh 230", carry=[".whl", ".data/fox2"]).
# The device lets a warm machine go after 30 s idle: call again at once. Carry (61 MiB of the 64):
# .whl: scripts/device_wheels.py (40 MiB: pycolmap 3.13, two wheels trimmed, tensorly and rawpy stubbed);
# .data/fox2: scripts/downscale_scene.py --factor 2; .data/redkitchen: scripts/slim_7scenes.py.
set -u
end=$((SECONDS + ${1:-540}))
source scripts/device_env.sh .whl || exit 1
mkdir -p .bench
pgrep -f gpu_bench.sh > /dev/null || [ -f .bench/DONE ] || setsid nohup bash scripts/gpu_bench.sh >> .bench/job.log 2>&1 &
# One archive (the device returns at most 8 files), rewritten every 15 s: a call cut off by the device
# budget still returns what was done.
pack() {
  (cd .bench && find . \( -name bench.json -o -name bench.md -o -name '*.log' -o -name 'lm_bench.json' -o -name parity.json \
    -o -name '*_ops.json' -o -name memory.json -o -name summary.json -o -name results.json -o -name poses.txt -o -name DONE \) -not -path './cache*' -print0 \
    | tar -czf "$OUT/bench.tgz.part" --null -T -) && mv "$OUT/bench.tgz.part" "$OUT/bench.tgz"
}
while [ $SECONDS -lt $end ] && [ ! -f .bench/DONE ]; do sleep 15; pack; done
nvidia-smi --query-gpu=name,memory.used --format=csv,noheader
pack
cd .bench
tail -n 5 steps.log job.log demo.log 2>/dev/null

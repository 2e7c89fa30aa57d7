#!/usr/bin/env bash
# Every CUDA result file in one call on the GPU machine (see README, "Benchmark results"):
#   tools/gpu_suite.sh WHEELS_DIR SCENES_DIR OUT_DIR
# Installs the wheels into /tmp/site, then, with cuda_ad_rgb on the benchmark scenes: the
# presets and the ablation of the baseline in one run, the tuner, and auto beside kepler.
set -euo pipefail
wheels=${1:?wheels folder}; scenes=${2:?scenes folder}; out=${3:?output folder}
python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site "$wheels"/*.whl
export PYTHONPATH=/tmp/site:$PWD TRAVLAB_SCENES=$scenes TRAVLAB_CACHE=/tmp/travlab-cache
mkdir -p "$out"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv > "$out/gpu.txt"
cat "$out/gpu.txt"
run() { python3 -m plugin.cli "$@" 2>&1 | grep -E '│|┃|wrote|best|error|Error|^[a-z_]+: ' || true; }
run bench sibenik crytek_sponza --variant cuda_ad_rgb --configs baseline,tesla,fermi,kepler \
    --ablate baseline --json "$out/bench_presets_ablation.json"
run tune sibenik crytek_sponza --variant cuda_ad_rgb --res 1024x768 --spp2 8 --json "$out/tune.json"
run bench sibenik crytek_sponza --variant cuda_ad_rgb --configs auto,kepler,baseline \
    --json "$out/bench_auto.json"
cp /tmp/travlab-cache/tuning.json "$out/tuning.json" 2>/dev/null || true

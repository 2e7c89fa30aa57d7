#!/usr/bin/env bash
# Every CUDA result file the README and the notebooks use, on the GPU machine:
#   tools/gpu_suite.sh WHEELS_DIR SCENES_DIR OUT_DIR [all|1|2]
# all (default): both phases in one call (about 5 minutes on an H100);
# 1: presets + integer min/max, one file per scene; 2: the ablation, the tuner, auto vs kepler.
# Installs the wheels into /tmp/site and runs cuda_ad_rgb on the benchmark scenes.
set -euo pipefail
wheels=${1:?wheels folder}; scenes=${2:?scenes folder}; out=${3:?output folder}; phase=${4:-all}
python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site "$wheels"/*.whl
export PYTHONPATH=/tmp/site:$PWD TRAVLAB_SCENES=$scenes TRAVLAB_CACHE=/tmp/travlab-cache
mkdir -p "$out"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv > "$out/gpu.txt"
cat "$out/gpu.txt"
run() { python3 -m plugin.cli "$@" 2>&1 | grep -E '│|┃|wrote|best|error|Error|FAILED|failed|^[a-z_]+: ' || true; }
if [ "$phase" != 2 ]; then
    for scene in sibenik crytek_sponza; do      # one file per scene: each lands even if time runs out
        run bench $scene --variant cuda_ad_rgb --json "$out/bench_presets_$scene.json" \
            --configs baseline,tesla,fermi,kepler,baseline:int_minmax=true
    done
fi
if [ "$phase" != 1 ]; then
    run bench sibenik crytek_sponza --variant cuda_ad_rgb --json "$out/ablation_baseline.json" \
        --configs baseline --ablate baseline
    run tune sibenik crytek_sponza --variant cuda_ad_rgb --res 512x384 --spp2 8 --json "$out/tune.json"
    cp /tmp/travlab-cache/tuning.json "$out/tuning.json" 2>/dev/null || true
    run bench sibenik crytek_sponza --variant cuda_ad_rgb --configs auto,kepler --json "$out/bench_auto.json"
fi

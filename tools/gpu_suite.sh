#!/usr/bin/env bash
# Every CUDA result file the README and the notebooks use, on the GPU machine:
#   tools/gpu_suite.sh WHEELS_DIR SCENES_DIR OUT_DIR [all|1|2|3|4]
# all (default): every phase (more than one 10-minute call: run them one by one there);
# 1: presets + integer min/max, one file per scene; 2: the ablation, the tuner, auto vs kepler;
# 3: the cwbvh8 layout beside bvh2, and each builder's trees; 4: the tuner (layout included)
# and auto vs kepler again.
# Installs the wheels into /tmp/site and runs cuda_ad_rgb on the benchmark scenes.
set -euo pipefail
wheels=${1:?wheels folder}; scenes=${2:?scenes folder}; out=${3:?output folder}; phase=${4:-all}
python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site "$wheels"/*.whl
export PYTHONPATH=/tmp/site:$PWD TRAVLAB_SCENES=$scenes TRAVLAB_CACHE=/tmp/travlab-cache
mkdir -p "$out"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv > "$out/gpu.txt"
cat "$out/gpu.txt"
run() { python3 -m plugin.cli "$@" 2>&1 | grep -E '│|┃|wrote|best|error|Error|FAILED|failed|^[a-z_]+: ' || true; }
if [ "$phase" = all ] || [ "$phase" = 1 ]; then
    for scene in sibenik crytek_sponza; do      # one file per scene: each lands even if time runs out
        run bench $scene --variant cuda_ad_rgb --json "$out/bench_presets_$scene.json" \
            --configs baseline,tesla,fermi,kepler,baseline:int_minmax=true
    done
fi
if [ "$phase" = all ] || [ "$phase" = 2 ]; then
    run bench sibenik crytek_sponza --variant cuda_ad_rgb --json "$out/ablation_baseline.json" \
        --configs baseline --ablate baseline
fi
wide=baseline:layout=cwbvh8:int_minmax=true
if [ "$phase" = all ] || [ "$phase" = 3 ]; then
    run bench sibenik crytek_sponza --variant cuda_ad_rgb --json "$out/cwbvh8.json" \
        --configs auto,baseline:layout=cwbvh8,$wide,$wide:loop=if_if,$wide:persistent=true,$wide:node_fetch=texture,$wide:triangle_test=watertight
    run bench sibenik crytek_sponza --variant cuda_ad_rgb --builder sah,sweep,sbvh \
        --configs auto,$wide --json "$out/builders.json"
fi
if [ "$phase" = all ] || [ "$phase" = 2 ] || [ "$phase" = 4 ]; then
    run tune sibenik crytek_sponza --variant cuda_ad_rgb --res 512x384 --spp2 8 --json "$out/tune.json"
    cp /tmp/travlab-cache/tuning.json "$out/tuning.json" 2>/dev/null || true
    run bench sibenik crytek_sponza --variant cuda_ad_rgb --configs auto,kepler --json "$out/bench_auto.json"
fi

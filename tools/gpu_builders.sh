#!/usr/bin/env bash
# On the GPU machine, in one call: the device builders checked and timed on cuda_ad_rgb
# (tools/gpu_device_build.py), then travlab bench on hall:2M per builder and layout, then
# hall:20M end to end (generation first, untimed; then the bench's wall time), OptiX beside;
# last, packets against per-ray traversal on the benchmark scenes (the 2009 paper's question).
# Each step has its own time limit, so what finished comes back even if a later one does not.
#   tools/gpu_builders.sh WHEELS_DIR SCENES_DIR OUT_DIR
set -uo pipefail
wheels=${1:?wheels folder}; scenes=${2:?scenes folder}; out=${3:?output folder}
python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site "$wheels"/*.whl
export PYTHONPATH=/tmp/site:$(realpath "$wheels")/site_extra:$PWD/src:$PWD TRAVLAB_SCENES=$scenes TRAVLAB_CACHE=/tmp/travlab-cache
mkdir -p "$out"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv | tee "$out/gpu.txt"
tl=(python3 -c "import sys; from travlab.plugin.cli import main; sys.exit(main())")   # an array: timeout runs it
# step SECONDS CMD...: CMD under a time limit; a limit of 0 skips it.
step() { local limit=$1; shift; if [ "$limit" -gt 0 ]; then timeout "$limit" "$@"; fi; }
timeout 200 python3 tools/gpu_device_build.py --out "$out/device_build.json" sibenik crytek_sponza hall:2M 2>&1 | tail -30
step 150 "${tl[@]}" bench hall:2M --variant cuda_ad_rgb --builder sah,lbvh,ploc,ploc+treelet \
    --configs auto,baseline:layout=cwbvh8:int_minmax=true --json "$out/bench_hall2M.json" 2>&1 | tail -12
timeout 100 python3 -c "from travlab.scenes.search import resolve; print(resolve('hall:20M'))" 2>&1 | tail -2
start=$(date +%s)
step 150 "${tl[@]}" bench hall:20M --variant cuda_ad_rgb --builder ploc --configs auto,baseline:layout=cwbvh8:int_minmax=true \
    --json "$out/bench_hall20M.json" 2>&1 | tail -8
echo "hall:20M bench wall seconds (scene generated beforehand): $(( $(date +%s) - start ))" | tee "$out/hall20M_wall.txt"
step 150 "${tl[@]}" bench sibenik crytek_sponza --variant cuda_ad_rgb --res 1024x768 --spp2 8 \
    --configs baseline,auto,baseline:packet=4,baseline:packet=8,baseline:packet=16 --json "$out/packets.json" 2>&1 | tail -12

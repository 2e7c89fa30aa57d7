#!/usr/bin/env bash
# On the GPU machine, in one call of under 10 minutes: the open GPU measurements in order of
# priority, each with its own time limit so that what finished comes back if a later step
# does not: (1) the kernels' CUDA-vs-LLVM check, (2) the same-run A/B of the pre-refactor tree
# against this one (issues 15, 13), (3) packets against per-ray traversal on both layouts
# (issue 14), (4) the device builders (issue 16), (5) the instanced forest beside OptiX (issue 12),
# (6) the uncompressed 8-wide node (issue 14).
#   tools/gpu_session.sh WHEELS_DIR SCENES_DIR OLD_TREE OUT_DIR
# Each step's limit in seconds can be lowered for a shorter call: T_TEST, T_AB, T_PACK, T_BUILD,
# T_FOREST, T_VAR (0 skips the step).
set -uo pipefail
wheels=${1:?wheels folder}; scenes=${2:?scenes folder}; old=${3:?old source tree}; out=${4:?output folder}
python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site "$wheels"/*.whl
export PYTHONPATH=/tmp/site:$(realpath "$wheels")/site_extra:$PWD/src:$PWD TRAVLAB_SCENES=$(realpath "$scenes") TRAVLAB_CACHE=/tmp/travlab-cache
mkdir -p "$out"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv | tee "$out/gpu.txt"
tl=(python3 -c "import sys; from travlab.plugin.cli import main; sys.exit(main())")   # an array: timeout runs it
# step SECONDS CMD...: CMD under a time limit; a limit of 0 skips it.
step() { local limit=$1; shift; if [ "$limit" -gt 0 ]; then timeout "$limit" "$@"; fi; }
if python3 -c "import pytest" 2>/dev/null; then
    step ${T_TEST:-90} python3 -m pytest -q -p no:cacheprovider -rs tests/test_gpu.py 2>&1 | tail -3 | tee "$out/test_gpu.txt"
fi
step ${T_AB:-200} python3 tools/ab_bench.py --trees "$old" . --rounds 1 --out "$out/refactor_ab.json" -- \
    sibenik crytek_sponza --variant cuda_ad_rgb --configs baseline,auto,baseline:layout=cwbvh8:int_minmax=true 2>&1 \
    | grep -E "^round|wrote|rror" | tail -5
step ${T_PACK:-110} "${tl[@]}" bench sibenik crytek_sponza --variant cuda_ad_rgb --res 1024x768 --spp2 8 \
    --configs baseline,auto,baseline:packet=4,baseline:packet=8,baseline:layout=cwbvh8:packet=4 \
    --json "$out/packets.json" 2>&1 | tail -3
step ${T_BUILD:-100} python3 tools/gpu_device_build.py --out "$out/device_build.json" sibenik crytek_sponza hall:2M 2>&1 | tail -8
step ${T_FOREST:-60} "${tl[@]}" bench forest --variant cuda_ad_rgb --res 1024x768 --spp2 8 \
    --configs baseline,auto,baseline:layout=cwbvh8:int_minmax=true --json "$out/forest.json" 2>&1 | tail -3
# (6) if time is left: the uncompressed 8-wide node against the quantised one (issue 14 item 5)
step ${T_VAR:-60} python3 tools/cwbvh8_variants.py sibenik crytek_sponza --variant cuda_ad_rgb --res 1024x768 --spp2 8 \
    --rounds 2 --only "cwbvh8,cwbvh8 float" --out "$out/variants" 2>&1 | tail -3
ls -la "$out"

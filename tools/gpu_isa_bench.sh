#!/usr/bin/env bash
# On the GPU machine's host CPU (an AVX-512 Xeon there), in one call: tools/isa_bench.py with
# Mitsuba's LLVM variant, native (AVX-512) and held to AVX2, against Embree in the same runs.
#   tools/gpu_isa_bench.sh FOLDER OUT_DIR [RES] [ROUNDS] [CONFIGS]
# FOLDER (carried, ignored by git) holds the drjit and openexr wheels, site_extra/ (rich and its
# pure-Python dependencies), scenes/ (sibenik, crytek_sponza, scenes.json) and mitsuba_llvm.tar.xz:
# the files of the trimmed CUDA wheel in ../shared/device/wheels, taken from the full cp312 mitsuba
# 3.9.1 wheel with mitsuba/llvm_ad_rgb.cpython-312-x86_64-linux-gnu.so in place of the cuda_ad_rgb
# module (about 15 MB as tar.xz; the whole wheel does not fit the transfer). Dr.Jit's LLVM back end
# uses the host's libLLVM (17 there).
set -uo pipefail
folder=${1:?folder}; out=${2:?output folder}; res=${3:-512x384}; rounds=${4:-3}
configs=${5:-auto,auto:stack_top=0}
python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site "$folder"/*.whl
tar -xJf "$folder/mitsuba_llvm.tar.xz" -C /tmp/site
export PYTHONPATH=/tmp/site:$(realpath "$folder")/site_extra:$PWD/src:$PWD TRAVLAB_SCENES=$(realpath "$folder")/scenes
export TRAVLAB_CACHE=/tmp/travlab-cache
if [ -z "${DRJIT_LIBLLVM_PATH:-}" ]; then
    export DRJIT_LIBLLVM_PATH=$(ls /usr/lib/x86_64-linux-gnu/libLLVM-1[6-9].so.1 2>/dev/null | tail -1)
fi
mkdir -p "$out"
lscpu | grep -E "Model name|^CPU\(s\)|Core|Socket" | tee "$out/cpu.txt"
isas=native; if command -v cc >/dev/null || command -v gcc >/dev/null; then isas=native,avx2; fi
python3 tools/isa_bench.py --isas "$isas" --rounds "$rounds" --out "$out/isa.json" -- sibenik crytek_sponza \
    --res "$res" --spp2 8 --builder dsbvh+treelet --configs "$configs" 2>&1 \
    | grep -E "ratio|^sibenik|^crytek|wrote|rror|Traceback"

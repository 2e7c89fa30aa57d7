#!/usr/bin/env bash
# On the GPU machine, in one call: install the wheels, check that the kernels give the same
# hits on cuda_ad_rgb as on llvm_ad_rgb, then the same-run benchmark of an old source tree
# against this one (tools/ab_bench.py) on the benchmark scenes at the paper's protocol.
#   tools/gpu_ab.sh WHEELS_DIR SCENES_DIR OLD_TREE OUT_DIR [CONFIGS] [ROUNDS]
set -uo pipefail
wheels=${1:?wheels folder}; scenes=${2:?scenes folder}; old=${3:?old source tree}; out=${4:?output folder}
configs=${5:-baseline,auto,kepler,baseline:triangle_test=moller_trumbore,baseline:layout=cwbvh8:int_minmax=true}
rounds=${6:-2}
python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site "$wheels"/*.whl
# site_extra: pure-Python packages the wheels do not bring (rich, for the tables), if there
export PYTHONPATH=/tmp/site:$(realpath "$wheels")/site_extra:$PWD TRAVLAB_SCENES=$scenes TRAVLAB_CACHE=/tmp/travlab-cache
mkdir -p "$out"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv | tee "$out/gpu.txt"
if python3 -c "import pytest" 2>/dev/null; then
    python3 -m pytest -q -p no:cacheprovider -rs tests/test_gpu.py 2>&1 | tail -3 | tee "$out/test_gpu.txt"
else
    echo "pytest not installed here: tests/test_gpu.py not run" | tee "$out/test_gpu.txt"
fi
python3 tools/ab_bench.py --trees "$old" . --rounds "$rounds" --out "$out/ab.json" -- \
    sibenik crytek_sponza --variant cuda_ad_rgb --configs "$configs" 2>&1 \
    | grep -E "^round|^scene|^sibenik|^crytek|wrote $out|rror" 

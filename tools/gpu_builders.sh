#!/usr/bin/env bash
# On the GPU machine, in one call: the large-scene measurements of issue 16, each step under its
# own time limit so that what finished comes back if a later step does not: (1) the kernels'
# CUDA-vs-LLVM check, (2) the device builders timed on lego, crytek_sponza and hall:2M
# (tools/gpu_device_build.py), (3) hall:20M end to end (generation first, untimed; then the
# bench's wall time) with OptiX beside, both layouts, (4) the per-ray and packet kernels' generated
# code, (5) hall:2M per builder and layout.
#   tools/gpu_builders.sh WHEELS_DIR SCENES_DIR OUT_DIR
# PLY files may travel xz-compressed (name.ply.xz) to fit the carry limit; they are unpacked
# first. Step limits in seconds: T_TEST, T_BUILD, T_GEN, T_20M, T_SASS, T_2M (0 skips the step);
# BUILD_SCENES and BUILD_ARGS pass scenes and options to gpu_device_build.py; BIG names the large
# scene of step (3) (hall:20M unless told), whose files are named after it (bench_hall20M.json).
set -uo pipefail
wheels=${1:?wheels folder}; scenes=${2:?scenes folder}; out=${3:?output folder}
python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site "$wheels"/*.whl 2>&1 | grep -v "already exists"
python3 -c "import lzma, pathlib, shutil, sys
for p in pathlib.Path(sys.argv[1]).rglob('*.ply.xz'):
    with lzma.open(p) as src, open(p.with_suffix(''), 'wb') as dst: shutil.copyfileobj(src, dst)" "$scenes"
export PYTHONPATH=/tmp/site:$(realpath "$wheels")/site_extra:$PWD/src:$PWD TRAVLAB_SCENES=$(realpath "$scenes") TRAVLAB_CACHE=/tmp/travlab-cache PYTHONUNBUFFERED=1
mkdir -p "$out"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv | tee "$out/gpu.txt"
tl=(python3 -c "import sys; from travlab.plugin.cli import main; sys.exit(main())")   # an array: timeout runs it
# step SECONDS CMD...: CMD under a time limit; a limit of 0 skips it.
step() { local limit=$1; shift; if [ "$limit" -gt 0 ]; then timeout "$limit" "$@"; fi; }
if python3 -c "import pytest" 2>/dev/null; then
    step ${T_TEST:-90} python3 -m pytest -q -p no:cacheprovider -rs tests/test_gpu.py 2>&1 | tail -4 | tee "$out/test_gpu.txt"
fi
step ${T_BUILD:-200} python3 tools/gpu_device_build.py --out "$out/device_build.json" ${BUILD_ARGS:-} \
    ${BUILD_SCENES:-lego crytek_sponza hall:2M} 2>&1 | tail -30
big=${BIG:-hall:20M}; tag=${big//:/}
printf '%(%T)T generating %s\n' -1 "$big"
step ${T_GEN:-120} python3 -c "from travlab.scenes.search import resolve; import sys; print(resolve(sys.argv[1]))" "$big" 2>&1 | tail -2
start=$(date +%s)
step ${T_20M:-150} "${tl[@]}" bench "$big" --variant cuda_ad_rgb --builder ploc \
    --configs auto,baseline:layout=cwbvh8:int_minmax=true --json "$out/bench_$tag.json" 2>&1 \
    | while IFS= read -r line; do printf '%(%T)T %s\n' -1 "$line"; done | tee "$out/${tag}_log.txt" | tail -12
echo "$big bench wall seconds (scene generated beforehand): $(( $(date +%s) - start ))" | tee "$out/${tag}_wall.txt"
# the generated code of per-ray and packet kernels: registers, spills, SASS instructions (issue 14)
step ${T_SASS:-90} python3 tools/cwbvh8_variants.py sibenik --variant cuda_ad_rgb --res 512x384 --spp2 4 --rounds 1 \
    --only "bvh2 baseline,bvh2 packet=4,bvh2 packet=8,cwbvh8,cwbvh8 packet=4" --out "$out/packet_code" 2>&1 | tail -6
step ${T_2M:-150} "${tl[@]}" bench hall:2M --variant cuda_ad_rgb --builder sah,lbvh,ploc,ploc+treelet,dsbvh \
    --configs auto,baseline:layout=cwbvh8:int_minmax=true --json "$out/bench_hall2M.json" 2>&1 | tail -12
ls -la "$out"

#!/usr/bin/env bash
# Run on the GPU machine: install the carried wheels, list devices, run the
# projector tests on the GPU and the benchmarks. Results go to $OUT.
#
# Run from the repository root; the package is xray_projector/ there, so the
# root goes on PYTHONPATH. The wheels are the GPU machine's Python (3.12) ones,
# made here with `pip download --no-deps --only-binary=:all: --python-version 3.12
# --implementation cp --platform manylinux_2_28_x86_64 ... -d .whl/cp312` for pyopencl
# and its needs (pytools, platformdirs, siphash24, typing_extensions; openexr,
# hypothesis for the tests), and travel as `carry: [".whl/cp312"]`. They sit in a
# folder of their own: .whl/ itself holds the Blender extension's wheels of every
# platform (too large to carry, and pip refuses the foreign ones).
set -uo pipefail
wheels="${WHEELS:-.whl/cp312}"
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site "$wheels"/*.whl || exit 1
export PYTHONPATH="/tmp/site:$PWD"
export PYTHONUNBUFFERED=1
out="${OUT:-/tmp/out}"; mkdir -p "$out"
python3 -m xray_projector devices 2>&1 | tee -a "$out/log.txt"
for step in "$@"; do
  case "$step" in
    tests) python3 -m pytest -q -p no:cacheprovider tests/test_projector.py tests/test_stress.py \
             tests/test_nurbs_projection.py tests/test_imaging.py tests/test_nurbs_gpu.py \
             tests/test_focal_spot.py 2>&1 | tee -a "$out/log.txt" ;;
    projector) python3 bench/projector.py --repeats 20 --views 32 --out "$out" 2>&1 | tee -a "$out/log.txt" ;;
    reconstruction) python3 bench/reconstruction.py --workers 14 --out "$out" 2>&1 | tee -a "$out/log.txt" ;;
    projection) python3 bench/projection.py --repeats 20 --sweep-views 360 --out "$out" 2>&1 | tee -a "$out/log.txt" ;;
    # figure beside the JSON in $out; copy it to docs/figures/ (or redraw: bench/pareto.py --replot)
    pareto) python3 bench/pareto.py --repeats 20 --views 360 --error-views 8 --workers 14 --out "$out" \
              --figure-dir "$out" 2>&1 | tee -a "$out/log.txt" ;;
    # issue 17: where a sweep's wall time goes, and how cost grows with triangles, pixels and views
    profile) for scene in heart mesh; do python3 bench/profile_sweep.py --scene "$scene" --views 360 --out "$out"; done \
               2>&1 | tee -a "$out/log.txt" ;;
    scaling) python3 bench/scaling.py --preset gpu --out "$out" 2>&1 | tee -a "$out/log.txt" ;;
    startup) python3 bench/startup.py --repeats 3 --out "$out" 2>&1 | tee -a "$out/log.txt" ;;
    absorption) python3 bench/absorption.py --out "$out" 2>&1 | tee -a "$out/log.txt" ;;
    # issue 16: a 256^3 CT volume at 640x480 (the RTK comparison only where itk-rtk is installed)
    volume) python3 bench/volume.py --out "$out" 2>&1 | tee -a "$out/log.txt" ;;
    writing) python3 bench/writing.py --views 360 --repeats 3 --out "$out" 2>&1 | tee -a "$out/log.txt" ;;
    memory) for budget in 2048 256; do python3 bench/memory.py --size 4096 --budget-mib $budget --out "$out"; done \
              2>&1 | tee -a "$out/log.txt" ;;
    *) python3 $step 2>&1 | tee -a "$out/log.txt" ;;
  esac
done

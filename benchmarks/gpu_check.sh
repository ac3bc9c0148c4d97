#!/usr/bin/env bash
# The GPU check, one prepared script (under 8 minutes on one H100): the card, the `gpu` tests of the three
# off-policy scripts, then benchmarks/bench.py on the 21 DMControl tasks at UTD 2 for MR.Q, Newt and TD3 at large
# and then base, each eager, --compile --cudagraphs and --compile (in that order, so the deadline drops the least
# telling runs first), as one table: ms per update, ms per act, env steps/s, hours per 10M env steps, peak memory
# (host, and GPU allocated). Test results stream one line each (-v), so a cut-off test phase still shows them.
#
#   bash benchmarks/gpu_check.sh [OUT_DIR]          # default benchmarks/gpu_check/
#
# Needs the project's requirements installed in the active Python (or .venv) and an NVIDIA GPU. The bench gets
# what is left of GPU_CHECK_BUDGET_S (default 450 s) after the tests (capped at GPU_TESTS_S, default 180 s);
# runs that no longer fit are rows saying so, and large runs come first (the design card's size). Inductor's
# cache (TORCHINDUCTOR_CACHE_DIR) is shared by the runs: the two compiled runs of a (script, size) share kernels.
set -uo pipefail
cd "$(dirname "$0")/.."
out=${1:-benchmarks/gpu_check}
mkdir -p "$out"
budget=${GPU_CHECK_BUDGET_S:-450}
start=$SECONDS
export MUJOCO_GL=egl PYTHONUNBUFFERED=1 TORCHINDUCTOR_CACHE_DIR=${TORCHINDUCTOR_CACHE_DIR:-/tmp/inductor_gpu_check}
if [ -z "${VIRTUAL_ENV:-}" ] && [ -f .venv/bin/activate ]; then . .venv/bin/activate; fi

nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader \
  || { echo "gpu_check: no NVIDIA GPU (nvidia-smi failed)" >&2; exit 2; }
python -c "import torch, sys; ok = torch.cuda.is_available(); print('torch', torch.__version__, 'CUDA', \
torch.version.cuda, torch.cuda.get_device_name() if ok else 'NO CUDA DEVICE'); sys.exit(0 if ok else 2)" || exit 2

echo "== gpu tests (at most ${GPU_TESTS_S:-180} s)"
timeout "${GPU_TESTS_S:-180}" python -m pytest -v --tb=short -m gpu -rfE -p no:cacheprovider \
  tests/test_mrq.py tests/test_newt.py tests/test_td3.py 2>&1 | tee "$out/gpu_tests.txt"
tests=${PIPESTATUS[0]}
[ "$tests" -eq 124 ] && echo "gpu tests: stopped at ${GPU_TESTS_S:-180} s"

left=$((budget - (SECONDS - start)))
echo "== bench: 21 dmcontrol tasks, UTD 2 (runs start within the next $left s)"
python benchmarks/bench.py --device cuda --suite dmcontrol --utd 2 --algos mrq newt td3 --sizes large base \
  --modes eager compile+cudagraphs compile --learning-starts 2100 --total-timesteps 2940 \
  --deadline-s "$left" --out "$out/bench.json" | tee "$out/bench.md"
bench=${PIPESTATUS[0]}
echo "gpu_check: gpu tests exit $tests, bench exit $bench, $((SECONDS - start)) s in total"
[ "$tests" -eq 0 ] && [ "$bench" -eq 0 ]

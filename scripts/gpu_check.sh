#!/usr/bin/env bash
# The prepared GPU check of the Table 1 issue (#12), for a GPU machine lent through the device
# tool: the card, then one DQN update's and one transfer step's time at paper scale (112x112,
# the paper's network) on it, in float32 and in mixed precision (bfloat16), this tree alone (that
# machine has no git history for a baseline).
#
# The lent machine has torch but not gymnasium, stable-baselines3 or omegaconf, and cannot reach
# a package index. So, here first (pip and the registry), once:
#   scripts/gpu_check.sh wheels        # the versions of .venv, as wheels into .whl/ (git-ignored)
# then through the device tool:
#   run(command="bash scripts/gpu_check.sh", carry=[".whl"], timeout_s=420)
# It writes $OUT/bench_dqn_cuda.txt (or .cache/gpu_check/ where OUT is unset). DEVICE=cpu runs
# the same steps on a machine without a GPU (to try the script).
#
# Paper-scale Table 1 trials need the whole pipeline (Hydra, MLflow and its database stack), which
# that machine lacks too; they are `make reproduce-table1 SCALE=paper OVERRIDES='device=cuda'` on a
# GPU box with `make install`.
set -euo pipefail
cd "$(dirname "$0")/.."
packages=(gymnasium stable_baselines3 omegaconf Farama-Notifications antlr4-python3-runtime)

if [ "${1:-}" = wheels ]; then
  py=.venv/bin/python
  pins=$("$py" -c "import sys; from importlib.metadata import version; print(' '.join(f'{p}=={version(p)}' for p in sys.argv[1:]))" "${packages[@]}")
  mkdir -p .whl
  # antlr4-python3-runtime 4.9.3 (omegaconf's pin) is published as a source archive only: build
  # its pure-Python wheel here; the others are pure-Python wheels already.
  for pin in $pins; do
    case $pin in
      antlr4-python3-runtime*) "$py" -m pip wheel --quiet --no-deps -w .whl "$pin" ;;
      *) "$py" -m pip download --quiet --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
           --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 -d .whl "$pin" ;;
    esac
  done
  ls .whl
  exit 0
fi

[ -n "$(ls .whl/*.whl 2>/dev/null)" ] || { echo "error: no wheels in .whl/: run 'scripts/gpu_check.sh wheels' here first" >&2; exit 2; }
python3 -m pip install --quiet --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/gpu_check_site .whl/*.whl
export PYTHONPATH="/tmp/gpu_check_site:$PWD/src" PYTHONUNBUFFERED=1
device=${DEVICE:-cuda}
out=${OUT:-.cache/gpu_check}
mkdir -p "$out"
if [ "$device" = cuda ]; then
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$out/card.txt"
fi
python3 bench/bench_dqn.py --baseline '' --device "$device" --only "112x112" --rounds 3 --updates 200 --steps 100 --precision bfloat16 \
  | tee "$out/bench_dqn_$device.txt"

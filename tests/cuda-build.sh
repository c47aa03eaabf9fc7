#!/usr/bin/env bash
# Compiles blimp with Candle's CUDA backend (`--features cuda`): Candle's CUDA kernels with
# nvcc (its build script) and a check of every crate and target with the feature. No GPU is
# needed, only the CUDA compiler: nvcc from $CUDA_HOME or PATH if there is one, otherwise
# NVIDIA's CUDA 13.0 compiler wheels from PyPI, installed into target/cuda-venv. Linking an
# executable also needs the CUDA driver and runtime libraries (libcuda, libcudart, libcublas,
# libcurand, libnvrtc), which a machine with the CUDA toolkit and a driver has; without them
# this script stops short of linking. The build goes to target/cuda, away from the CPU build.
#
#   bash tests/cuda-build.sh            # compute capability 9.0 (H100) unless set:
#   CUDA_COMPUTE_CAP=86 bash tests/cuda-build.sh
#   CUDA_LINK=1 bash tests/cuda-build.sh   # also link target/cuda/release/blimp
set -euo pipefail
cd "$(dirname "$0")/.."

if [ -z "${CUDA_HOME:-}" ] && ! command -v nvcc >/dev/null; then
  if [ ! -x target/cuda-venv/bin/python ]; then
    python3 -m venv target/cuda-venv
  fi
  # Pinned together: nvvm (cicc) must not be newer than ptxas.
  target/cuda-venv/bin/pip install --quiet --disable-pip-version-check \
    nvidia-cuda-nvcc==13.0.88 nvidia-nvvm==13.0.88 nvidia-cuda-runtime==13.0.96 \
    nvidia-cuda-cccl==13.0.85 nvidia-cuda-crt==13.0.88
  CUDA_HOME="$(ls -d "$PWD"/target/cuda-venv/lib/python3*/site-packages/nvidia/cu13)"
fi
if [ -n "${CUDA_HOME:-}" ]; then
  export CUDA_HOME PATH="$CUDA_HOME/bin:$PATH"
fi
export CUDA_COMPUTE_CAP="${CUDA_COMPUTE_CAP:-90}"
nvcc --version | tail -1
echo "== cargo check --release --workspace --all-targets --features cuda (compute capability $CUDA_COMPUTE_CAP)"
export CARGO_TARGET_DIR=target/cuda
cargo check --release --workspace --all-targets --features cuda
if [ -n "${CUDA_LINK:-}" ]; then
  # Where the CUDA libraries are installed: the executables too.
  cargo build --release --features cuda --bin blimp
  echo "built target/cuda/release/blimp"
fi

#!/usr/bin/env bash
# The README's benchmark figures, all in one run on one machine: the engine on `small-droid`
# (default build and, when built, the MKL build) and the server under 1-16 robots.
# Usage: scripts/bench.sh [OUT_FILE]   (MKL build: see README "Development")
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-/dev/stdout}
cargo build --release -q --bin imle-vla
bin=target/release/imle-vla
mkl=target/mkl/release/imle-vla
{
  echo "# $(date -u +%FT%TZ) $(nproc) cores, load $(cut -d' ' -f1-3 /proc/loadavg)"
  echo "## engine, default build (gemm)"
  $bin bench --config small-droid --iters 10 --warmup 2
  if [ -x "$mkl" ]; then
    echo "## engine, --features mkl"
    LD_LIBRARY_PATH=.venv-mkl/lib MKL_NUM_THREADS=2 OMP_NUM_THREADS=2 $mkl bench --config small-droid --iters 10 --warmup 2
  fi
  echo "## server, small-droid"
  $bin bench-serve --model small-droid --robots 1,8 --seconds 6 --rounds 5
  echo "## server, tiny"
  $bin bench-serve --model tiny --robots 1,8 --seconds 4 --rounds 5
} 2>&1 | tee "$out"

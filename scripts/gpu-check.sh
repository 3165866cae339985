#!/usr/bin/env bash
# The prepared GPU check (issue 15): on a machine with an NVIDIA GPU, runs the fixture parity tests
# on the GPU, then the engine benchmark at full size (pi05_droid, batch 1 and 8, in bf16, and f32
# against bf16 at batch 1) and the server under 8 robots, writing everything to one results file.
#
# The GPU machines have no Rust toolchain and no internet, so everything is built here first and
# carried there (the device tool carries at most 64 MiB):
#   deploy/build-cuda.sh                                   # the CUDA binary (target-cuda/release)
#   scripts/gpu-check.sh --prepare                         # + the parity test binary, into .gpu-check/
# then, on the GPU machine, from the repository root (carry `.gpu-check`):
#   scripts/gpu-check.sh                                   # writes $OUT/gpu-check.txt (or ./)
# and on any machine, to check the script and the commands it runs without a GPU:
#   scripts/gpu-check.sh --dry-run                         # CPU binary, tiny sizes, same steps
#
# Environment: CARGO_TARGET_DIR (where --prepare and --dry-run find builds), CUDA_TARGET_DIR
# (default target-cuda, as deploy/build-cuda.sh), OUT (results folder), CUDA_LIBS (folder of
# libcudart/libcublas/libcurand when they are not on the loader's path; the image's PyTorch
# ships them under site-packages/nvidia/*/lib and the script looks there itself).
set -euo pipefail
cd "$(dirname "$0")/.."
repo=$PWD
mode=run
case "${1:-}" in
  --prepare) mode=prepare ;;
  --dry-run) mode=dry ;;
  "") ;;
  -h | --help)
    sed -n '2,18p' "$0"
    exit 0
    ;;
  *)
    echo "unknown argument: $1 (try --help)" >&2
    exit 2
    ;;
esac
pack=$repo/.gpu-check
log() { printf '[gpu-check] %s\n' "$*" >&2; }

# Cargo prints the test executable it built as a JSON artifact; pick the one named `parity`.
parity_executable() {
  python3 -c '
import json, sys
for line in sys.stdin:
    try:
        m = json.loads(line)
    except ValueError:
        continue
    if m.get("reason") == "compiler-artifact" and m["target"]["name"] == "parity" and m.get("executable"):
        print(m["executable"])
'
}

if [ "$mode" = prepare ]; then
  cuda_target=${CUDA_TARGET_DIR:-$repo/target-cuda}
  [ -x "$cuda_target/release/imle-vla" ] || {
    log "no CUDA binary at $cuda_target/release/imle-vla: run deploy/build-cuda.sh first"
    exit 1
  }
  mkdir -p "$pack"
  cp "$cuda_target/release/imle-vla" "$pack/imle-vla"
  # The parity tests, built with the same CUDA environment build-cuda.sh sets up.
  exe=$(CARGO_TARGET_DIR=$cuda_target deploy/build-cuda.sh --run \
    cargo test --release --features cuda --test parity --no-run --message-format=json |
    parity_executable)
  [ -n "$exe" ] || {
    log "cargo did not report the parity test executable"
    exit 1
  }
  cp "$exe" "$pack/parity"
  du -sh "$pack" >&2
  log "carry .gpu-check (add it to .git/info/exclude) and run scripts/gpu-check.sh there"
  exit 0
fi

if [ "$mode" = dry ]; then
  target=${CARGO_TARGET_DIR:-$repo/target}
  # `cargo test` builds the binary too (with the test build's features): no second build of the
  # dependencies, as `cargo build` (without dev-dependencies' features) would make.
  cargo test -q --no-run
  bin=$target/debug/imle-vla
  parity=(cargo test -q --test parity)
  export IMLE_VLA_TEST_DEVICE=cpu
  full=tiny serve_model=tiny iters=2 seconds=2 rounds=1 robots=1,2 compare=--no-compare
  out_dir=${OUT:-$(mktemp -d)}
else
  bin=$pack/imle-vla
  [ -x "$bin" ] || {
    log "no $bin: run scripts/gpu-check.sh --prepare on the build machine and carry .gpu-check"
    exit 1
  }
  parity=("$pack/parity")
  export IMLE_VLA_TEST_DEVICE=cuda
  # The test binary was built elsewhere: point it at this checkout's copy of the fixture.
  export IMLE_VLA_FIXTURE_DIR=$repo/tests/fixtures/pi05-tiny
  if [ -z "${CUDA_LIBS:-}" ]; then
    CUDA_LIBS=$(python3 - <<'EOF' 2>/dev/null || true
import glob, os, site
dirs = []
for sp in site.getsitepackages():
    dirs += sorted(glob.glob(os.path.join(sp, "nvidia", "*", "lib")))
print(":".join(dirs))
EOF
    )
  fi
  export LD_LIBRARY_PATH="${CUDA_LIBS:-}${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
  full=pi05_droid serve_model=small-droid iters=10 seconds=6 rounds=3 robots=1,8 compare=
  out_dir=${OUT:-$repo}
fi

results=$out_dir/gpu-check.txt
status=0
step() {
  echo
  echo "## $* ($(date -u +%T))"
}
run() {
  echo "\$ $*"
  if ! "$@"; then
    echo "FAILED (exit $?): $*"
    status=1
  fi
}
{
  echo "# imle-vla gpu-check, mode=$mode, $(date -u +%FT%TZ)"
  echo "# host: $(nproc) cores, load $(cut -d' ' -f1-3 /proc/loadavg)"
  if command -v nvidia-smi > /dev/null; then
    nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader || true
  else
    echo "# no nvidia-smi"
  fi
  step "parity tests on ${IMLE_VLA_TEST_DEVICE}"
  run "${parity[@]}"
  for b in 1 8; do
    step "engine, config $full, batch $b, bf16"
    run "$bin" bench --config "$full" --batch "$b" --iters "$iters" --warmup 2 --dtype bf16
  done
  # f32 against bf16 in one run, alternating (on the GPU bf16 is every tensor; on the CPU of the
  # dry run it is the bf16 dense-layer path, AMX where the CPU has it).
  step "engine, config $full, batch 1, f32 vs bf16"
  run "$bin" bench --config "$full" --batch 1 --iters "$iters" --warmup 2 --dtype f32,bf16
  step "server, $serve_model, robots $robots"
  # shellcheck disable=SC2086 # $compare is one flag or none
  run "$bin" bench-serve --model "$serve_model" --robots "$robots" --seconds "$seconds" \
    --rounds "$rounds" $compare
  echo
  echo "# done, status $status"
} 2>&1 | tee "$results"
log "results: $results"
grep -q '^# done, status 0$' "$results"

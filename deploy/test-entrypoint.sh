#!/usr/bin/env bash
# Tests deploy/docker-entrypoint.sh against a fake imle-vla binary: IMLE_VLA_* variables become
# serve flags unless the binary reads them itself, empty ones are dropped, other commands pass
# through unchanged. Exits non-zero on the first failed expectation.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

# The fake binary: `serve --help` prints $FAKE_HELP; anything else prints its arguments, one a
# line, then the IMLE_VLA_* variables it was given.
cat >"$tmp/imle-vla" <<'FAKE'
#!/usr/bin/env bash
if [[ "$*" == "serve --help" ]]; then printf '%s\n' "${FAKE_HELP:-}"; exit 0; fi
printf 'arg:%s\n' "$@"
env | grep '^IMLE_VLA_' | grep -v '^IMLE_VLA_BIN=' | sort | sed 's/^/env:/'
FAKE
chmod +x "$tmp/imle-vla"

run() { env -i PATH="$PATH" IMLE_VLA_BIN="$tmp/imle-vla" "$@"; }
fail() {
  echo "test-entrypoint: FAIL: $1" >&2
  printf '%s\n' "$2" >&2
  exit 1
}
expect_line() { grep -qxF -- "$2" <<<"$1" || fail "expected line '$2'" "$1"; }
expect_no_line() { if grep -qxF -- "$2" <<<"$1"; then fail "unexpected line '$2'" "$1"; fi; }

# 1. A binary that does not read the environment: flags carry the configuration.
out="$(run IMLE_VLA_GRPC_PORT=6000 IMLE_VLA_API_KEY=s3cret IMLE_VLA_MAX_BATCH_SIZE= \
  IMLE_VLA_CHECKPOINT=/checkpoints/pi05 IMLE_VLA_ROBOT=libero IMLE_VLA_CPU=true \
  IMLE_VLA_PROTECT_HEALTH=false bash "$here/docker-entrypoint.sh")"
expect_line "$out" "arg:serve"
expect_line "$out" "arg:--grpc-port"
expect_line "$out" "arg:6000"
expect_line "$out" "arg:--api-key"
expect_line "$out" "arg:s3cret"
expect_line "$out" "arg:--checkpoint"
expect_line "$out" "arg:/checkpoints/pi05"
expect_line "$out" "arg:--robot"
expect_line "$out" "arg:libero"
expect_line "$out" "arg:--cpu" # a switch: no value follows
expect_no_line "$out" "arg:true"
expect_no_line "$out" "arg:--protect-health" # false: switch off
expect_no_line "$out" "arg:--max-batch-size"
expect_no_line "$out" "env:IMLE_VLA_MAX_BATCH_SIZE="
[[ "$(grep -c '^arg:' <<<"$out")" == 10 ]] || fail "expected exactly 10 arguments" "$out"

# 2. A binary whose clap reads the variables (help shows [env: ...]): no flags, so the API key
#    stays off the command line; the variable itself reaches the binary; empty ones are unset.
help='  --grpc-port <PORT>  [env: IMLE_VLA_GRPC_PORT=] [default: 50051]
  --api-key <KEY>     [env: IMLE_VLA_API_KEY]
  --max-batch-size <N> [env: IMLE_VLA_MAX_BATCH_SIZE=]'
out="$(run FAKE_HELP="$help" IMLE_VLA_GRPC_PORT=6000 IMLE_VLA_API_KEY=s3cret \
  IMLE_VLA_MAX_BATCH_SIZE= IMLE_VLA_HTTP_PORT=9000 bash "$here/docker-entrypoint.sh" serve --verbose)"
expect_no_line "$out" "arg:--api-key"
expect_no_line "$out" "arg:s3cret"
expect_no_line "$out" "arg:--grpc-port"
expect_line "$out" "env:IMLE_VLA_API_KEY=s3cret"
expect_no_line "$out" "env:IMLE_VLA_MAX_BATCH_SIZE="
# not read by this binary: passed as a flag, before the caller's own extra arguments
args="$(grep '^arg:' <<<"$out" | tr '\n' ' ')"
[[ "$args" == "arg:serve arg:--http-port arg:9000 arg:--verbose " ]] || fail "argument order" "$out"

# 3. Other commands run as given, without serve flags.
out="$(run IMLE_VLA_GRPC_PORT=6000 bash "$here/docker-entrypoint.sh" init-demo /models/x)"
[[ "$(grep '^arg:' <<<"$out" | tr '\n' ' ')" == "arg:init-demo arg:/models/x " ]] ||
  fail "pass-through of init-demo" "$out"

echo "test-entrypoint: 3 scenarios OK"

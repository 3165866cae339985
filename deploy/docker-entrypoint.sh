#!/usr/bin/env bash
# Container entrypoint: `serve` (the default) with its flags taken from IMLE_VLA_* variables;
# any other command runs the binary as given (e.g. `init-demo DIR`, `bench`).
#
# Why not rely on the binary alone: a variable the binary reads itself (clap shows it as
# `[env: NAME]` in `serve --help`) is left to it, so secrets such as the API key stay out of the
# process's command line; a variable it does not read is passed as its flag, so configuration by
# environment works either way.
set -euo pipefail

# IMLE_VLA_BIN only lets deploy/validate.sh test this script with a fake binary.
bin="${IMLE_VLA_BIN:-/usr/local/bin/imle-vla}"
if [[ $# -gt 0 && $1 != serve ]]; then
  exec "$bin" "$@"
fi
[[ $# -gt 0 ]] && shift

vars=(IMLE_VLA_CHECKPOINT IMLE_VLA_HOST IMLE_VLA_GRPC_PORT IMLE_VLA_HTTP_PORT IMLE_VLA_WS_PORT
  IMLE_VLA_MAX_BATCH_SIZE IMLE_VLA_MAX_QUEUE_DELAY_US IMLE_VLA_QUEUE_CAPACITY IMLE_VLA_API_KEY)
# An empty variable means "not configured": unset it, since clap would take "" as the value.
for var in "${vars[@]}"; do
  [[ -n ${!var:-} ]] || unset "$var"
done

help="$("$bin" serve --help 2>/dev/null || true)"
args=(serve)
flag() {
  local var=$1 name=$2
  [[ -n ${!var:-} ]] || return 0
  [[ $help == *"env: $var"* ]] && return 0
  args+=("$name" "${!var}")
}
flag IMLE_VLA_CHECKPOINT --checkpoint
flag IMLE_VLA_HOST --host
flag IMLE_VLA_GRPC_PORT --grpc-port
flag IMLE_VLA_HTTP_PORT --http-port
flag IMLE_VLA_WS_PORT --ws-port
flag IMLE_VLA_MAX_BATCH_SIZE --max-batch-size
flag IMLE_VLA_MAX_QUEUE_DELAY_US --max-queue-delay-us
flag IMLE_VLA_QUEUE_CAPACITY --queue-capacity
flag IMLE_VLA_API_KEY --api-key

# exec: the server becomes PID 1, so SIGTERM reaches it directly and its drain (readiness 503,
# in-flight work finishes, exit) runs.
exec "$bin" "${args[@]}" "$@"

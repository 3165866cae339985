#!/usr/bin/env bash
# Soak benchmark: `imle-vla serve` on the built-in model in its own process, 32 robots (each its
# own gRPC connection and Infer stream, closed loop) for 10 minutes, the server's RSS sampled
# every 10 s, with its live heap and the allocator's free bytes (from /metrics) beside it. Fails on any failed request or when RSS grows 5% or more after the first minute.
#
#   scripts/soak.sh                      # 32 robots, 600 s
#   ROBOTS=8 DURATION_S=60 WARMUP_S=10 scripts/soak.sh   # shorter
#   BIN=target/release/imle-vla scripts/soak.sh          # a binary built already
set -euo pipefail
cd "$(dirname "$0")/.."
ROBOTS=${ROBOTS:-32}
DURATION=${DURATION_S:-600}
WARMUP=${WARMUP_S:-60}
PORT=${PORT:-50151}
if [ -z "${BIN:-}" ]; then # BIN=path/to/imle-vla uses a binary built already
  cargo build --release --bin imle-vla
  BIN=${CARGO_TARGET_DIR:-target}/release/imle-vla
fi
"$BIN" serve --host 127.0.0.1 --grpc-port "$PORT" --http-port $((PORT + 1)) --ws-port $((PORT + 2)) \
  > /tmp/imle-vla-soak-server.log 2>&1 &
SERVER=$!
trap 'kill "$SERVER" 2>/dev/null || true' EXIT
for _ in $(seq 1 600); do
  if curl -sf "http://127.0.0.1:$((PORT + 1))/readyz" > /dev/null 2>&1; then break; fi
  kill -0 "$SERVER" || { cat /tmp/imle-vla-soak-server.log; exit 1; }
  sleep 0.5
done
echo "machine: $(nproc) cores; load average before: $(cut -d' ' -f1-3 /proc/loadavg)"
"$BIN" soak --addr "127.0.0.1:$PORT" --pid "$SERVER" --robots "$ROBOTS" --seconds "$DURATION" \
  --warmup-s "$WARMUP" --metrics-addr "127.0.0.1:$((PORT + 1))"
echo "load average after: $(cut -d' ' -f1-3 /proc/loadavg)"

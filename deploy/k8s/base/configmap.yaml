# Server configuration by environment (the IMLE_VLA_* variables map to `imle-vla serve` flags).
# Unset keys keep the server's defaults. The API key belongs in the Secret `imle-vla-api-key`
# (key `api-key`), e.g. `kubectl create secret generic imle-vla-api-key --from-literal=api-key=...`.
apiVersion: v1
kind: ConfigMap
metadata:
  name: imle-vla-config
data:
  IMLE_VLA_CHECKPOINT: /models/default
  IMLE_VLA_HOST: 0.0.0.0
  IMLE_VLA_GRPC_PORT: "50051"
  IMLE_VLA_HTTP_PORT: "8080"
  IMLE_VLA_WS_PORT: "8000"
  IMLE_VLA_MAX_BATCH_SIZE: "8"
  IMLE_VLA_MAX_QUEUE_DELAY_US: "2000"
  IMLE_VLA_QUEUE_CAPACITY: "64"
  RUST_LOG: info

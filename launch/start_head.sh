#!/usr/bin/env bash
# Start the Ray head of an embrl cluster. NODE_IP defaults to 127.0.0.1 (one machine); on a real cluster set it
# to this node's address on the cluster network. GPUs are detected; NUM_GPUS overrides.
set -euo pipefail
NODE_IP=${NODE_IP:-127.0.0.1}
PORT=${PORT:-6379}
DASHBOARD_HOST=${DASHBOARD_HOST:-127.0.0.1}
export RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0   # keep every Ray port on NODE_IP
args=(--head --node-ip-address "$NODE_IP" --port "$PORT" --dashboard-host "$DASHBOARD_HOST" --disable-usage-stats)
[ -n "${NUM_GPUS:-}" ] && args+=(--num-gpus "$NUM_GPUS")
[ -n "${NUM_CPUS:-}" ] && args+=(--num-cpus "$NUM_CPUS")
exec ray start "${args[@]}"

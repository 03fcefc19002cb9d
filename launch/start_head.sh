#!/usr/bin/env bash
# Start the Ray head of an embrl cluster: NODE_IP=<this node's address on the cluster network> launch/start_head.sh
# NODE_IP defaults to 127.0.0.1 (one machine). Ray's ports (GCS on PORT, raylet, object manager, workers) serve on
# NODE_IP; the dashboard and its job API (`embrl submit`) on DASHBOARD_HOST, 127.0.0.1 unless you set it.
# GPUs are detected; NUM_GPUS / NUM_CPUS override, TEMP_DIR moves Ray's session files (default /tmp/ray).
set -euo pipefail
NODE_IP=${NODE_IP:-127.0.0.1}
PORT=${PORT:-6379}
DASHBOARD_HOST=${DASHBOARD_HOST:-127.0.0.1}
DASHBOARD_PORT=${DASHBOARD_PORT:-8265}
# RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 keeps a one-machine head on loopback (without it Ray also listens on the
# machine's address), but in a worker's environment it makes `ray start --address` refuse to join: a cluster has none
if [ "$NODE_IP" = 127.0.0.1 ]; then export RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0; else unset RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER; fi
# Ray authenticates its nodes, drivers and job clients with one token; a cluster head without one gets one made here
# (~/.ray/auth_token), to be copied to every worker node and to where `embrl submit` runs
if [ "$NODE_IP" != 127.0.0.1 ] && [ "${RAY_AUTH_MODE:-token}" != disabled ] && [ -z "${RAY_AUTH_TOKEN:-}" ] \
   && [ -z "${RAY_AUTH_TOKEN_PATH:-}" ] && [ ! -s "$HOME/.ray/auth_token" ]; then
  ray get-auth-token --generate >/dev/null
  echo "start_head.sh: made a Ray auth token in $HOME/.ray/auth_token; copy it to the same place on every worker node"
fi
args=(--head --node-ip-address "$NODE_IP" --port "$PORT" --dashboard-host "$DASHBOARD_HOST"
      --dashboard-port "$DASHBOARD_PORT" --disable-usage-stats)
[ -n "${NUM_GPUS:-}" ] && args+=(--num-gpus "$NUM_GPUS")
[ -n "${NUM_CPUS:-}" ] && args+=(--num-cpus "$NUM_CPUS")
[ -n "${TEMP_DIR:-}" ] && args+=(--temp-dir "$TEMP_DIR")
exec ray start "${args[@]}"

#!/usr/bin/env bash
# Join a worker node to the embrl cluster: HEAD=<head ip>:<port> NODE_IP=<this node's ip> launch/start_worker.sh
set -euo pipefail
: "${HEAD:?set HEAD=<head ip>:6379}"
NODE_IP=${NODE_IP:?set NODE_IP to this node\'s address}
export RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0
args=(--address "$HEAD" --node-ip-address "$NODE_IP" --disable-usage-stats)
[ -n "${NUM_GPUS:-}" ] && args+=(--num-gpus "$NUM_GPUS")
exec ray start "${args[@]}"

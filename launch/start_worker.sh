#!/usr/bin/env bash
# Join a worker node to the embrl cluster: HEAD=<head ip>:<port> NODE_IP=<this node's ip> launch/start_worker.sh
# Ray's ports on this node serve on NODE_IP. NUM_GPUS / NUM_CPUS override detection; TEMP_DIR as for the head.
set -euo pipefail
: "${HEAD:?set HEAD=<head ip>:6379}"
NODE_IP=${NODE_IP:?set NODE_IP to this node\'s address}
case "$NODE_IP" in 127.*|localhost)
  echo "start_worker.sh: NODE_IP=$NODE_IP is loopback; a worker joins with its address on the cluster network (one machine needs no worker)" >&2
  exit 2;;
esac
# with RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 in the environment `ray start --address` refuses to join
unset RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER
args=(--address "$HEAD" --node-ip-address "$NODE_IP" --disable-usage-stats)
[ -n "${NUM_GPUS:-}" ] && args+=(--num-gpus "$NUM_GPUS")
[ -n "${NUM_CPUS:-}" ] && args+=(--num-cpus "$NUM_CPUS")
[ -n "${TEMP_DIR:-}" ] && args+=(--temp-dir "$TEMP_DIR")
exec ray start "${args[@]}"

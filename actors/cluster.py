"""Starting or joining Ray: local clusters bind to 127.0.0.1; every actor gets the environment it needs."""

from __future__ import annotations

import os
from typing import Any, Dict

ACTOR_ENV = {
    "OMP_NUM_THREADS": "1",  # the CPUs are shared by every process on a small machine
    "TOKENIZERS_PARALLELISM": "false",
    "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0",
}


def actor_env(cfg: Any) -> Dict[str, str]:
    env = dict(ACTOR_ENV)
    env["OMP_NUM_THREADS"] = str(cfg.resources.actor_threads)
    if not cfg.resources.use_gpu:
        env["DS_ACCELERATOR"] = "cpu"
        env["CUDA_VISIBLE_DEVICES"] = ""
    for k in ("VLLM_ENABLE_V1_MULTIPROCESSING", "VLLM_CPU_KVCACHE_SPACE", "VLLM_HOST_IP", "HF_HUB_OFFLINE"):
        if k in os.environ:
            env[k] = os.environ[k]
    return env


def starts_local_cluster(cfg: Any) -> bool:
    return not (cfg.resources.ray_address or os.environ.get("RAY_ADDRESS"))


def bind_local_to_loopback(cfg: Any) -> None:
    """Call before anything imports `ray`: Ray reads RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER once, at import, and without
    it a local cluster's GCS, raylet and workers listen on every interface. Only for a cluster this process starts:
    the variable also stops a driver from joining a multi-node cluster."""
    if starts_local_cluster(cfg):
        os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"  # even when set to 1: a local run never listens outside
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")


def init_ray(cfg: Any) -> bool:
    """Returns True when this call started the cluster (so the caller shuts it down)."""
    bind_local_to_loopback(cfg)
    import ray

    if ray.is_initialized():
        return False
    address = cfg.resources.ray_address or os.environ.get("RAY_ADDRESS")
    runtime_env = {"env_vars": actor_env(cfg)}
    if address:
        # inside `ray job submit` the job's runtime env (launch/submit.py) and ours name the same variables
        os.environ.setdefault("RAY_OVERRIDE_JOB_RUNTIME_ENV", "1")
        ray.init(address=address, runtime_env=runtime_env, log_to_driver=True)
        return False
    from ray._private import ray_constants

    if ray_constants.ENABLE_RAY_CLUSTER:
        raise RuntimeError("a local Ray cluster would listen on every interface: `ray` was imported before "
                           "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 was set; call actors.cluster.bind_local_to_loopback "
                           "(or set the variable) before the first `import ray`")
    ray.init(num_cpus=cfg.resources.num_cpus, include_dashboard=False, _node_ip_address="127.0.0.1",
             runtime_env=runtime_env, log_to_driver=True, configure_logging=False)
    return True

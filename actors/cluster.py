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
    if not cfg.resources.use_gpu:
        env["DS_ACCELERATOR"] = "cpu"
        env["CUDA_VISIBLE_DEVICES"] = ""
    for k in ("VLLM_ENABLE_V1_MULTIPROCESSING", "VLLM_CPU_KVCACHE_SPACE", "VLLM_HOST_IP", "HF_HUB_OFFLINE"):
        if k in os.environ:
            env[k] = os.environ[k]
    return env


def init_ray(cfg: Any) -> bool:
    """Returns True when this call started the cluster (so the caller shuts it down)."""
    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")  # without it Ray binds to the network address
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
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
    ray.init(num_cpus=cfg.resources.num_cpus, include_dashboard=False, _node_ip_address="127.0.0.1",
             runtime_env=runtime_env, log_to_driver=True, configure_logging=False)
    return True

"""Starting or joining Ray: local clusters bind to 127.0.0.1; every actor gets the environment it needs. Joining a
cluster has deadlines: Ray retries a dead or silent address for as long as it is left to."""

from __future__ import annotations

import logging
import os
import socket
import threading
from typing import Any, Callable, Dict, Optional, Tuple, TypeVar
from urllib.parse import urlsplit

from embrl.errors import RunError

T = TypeVar("T")

PROBE_TIMEOUT_S = 5.0  # a TCP connect to the address first: nothing listening fails here, not after minutes of retries
JOIN_TIMEOUT_S = 60.0  # ray.init against a GCS that accepts connections and never answers retries without end
DEFAULT_PORTS = {"http": 80, "https": 443, "ray": 10001}

ACTOR_ENV = {
    "OMP_NUM_THREADS": "1",  # the CPUs are shared by every process on a small machine
    "TOKENIZERS_PARALLELISM": "false",
    "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0",
}


def actor_env(cfg: Any) -> Dict[str, str]:
    env = dict(ACTOR_ENV)
    if cfg.resources.actor_threads:
        env["OMP_NUM_THREADS"] = str(cfg.resources.actor_threads)
    elif cfg.resources.use_gpu:
        del env["OMP_NUM_THREADS"]  # each learner rank sizes itself to its node (actor_threads); Ray's default for others
    if not cfg.resources.use_gpu:
        env["DS_ACCELERATOR"] = "cpu"
        env["CUDA_VISIBLE_DEVICES"] = ""
    for k in ("VLLM_ENABLE_V1_MULTIPROCESSING", "VLLM_CPU_KVCACHE_SPACE", "VLLM_HOST_IP", "HF_HUB_OFFLINE"):
        if k in os.environ:
            env[k] = os.environ[k]
    return env


def actor_threads(cfg: Any, cpu_count: Optional[int], gpus_on_node: int) -> int:
    """Torch threads for a learner rank or the reference: resources.actor_threads when set; else 1 on a CPU run (every
    actor shares the machine) and, on a GPU run, the node's CPUs over its GPUs, one rank per GPU."""
    if cfg.resources.actor_threads:
        return int(cfg.resources.actor_threads)
    if not cfg.resources.use_gpu:
        return 1
    return max(1, (cpu_count or 1) // max(1, gpus_on_node))


def set_actor_threads(cfg: Any) -> int:
    """In the actor, before any model is built: OMP_NUM_THREADS (what DeepSpeed's CPU Adam and later processes read)
    and torch's own pool."""
    import torch

    n = actor_threads(cfg, os.cpu_count(), torch.cuda.device_count() if cfg.resources.use_gpu else 0)
    os.environ["OMP_NUM_THREADS"] = str(n)
    torch.set_num_threads(n)
    return n


def starts_local_cluster(cfg: Any) -> bool:
    return not (cfg.resources.ray_address or os.environ.get("RAY_ADDRESS"))


def bind_local_to_loopback(cfg: Any) -> None:
    """Call before anything imports `ray`: Ray reads RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER once, at import, and without
    it a local cluster's GCS, raylet and workers listen on every interface. Only for a cluster this process starts:
    the variable also stops a driver from joining a multi-node cluster."""
    if starts_local_cluster(cfg):
        os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"  # even when set to 1: a local run never listens outside
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")


def endpoint(address: str) -> Optional[Tuple[str, int]]:
    """(host, port) of "host:port" or "scheme://host[:port][/path]"; None where there is nothing to probe ("auto",
    "local", no port)."""
    if address in ("auto", "local"):
        return None
    parts = urlsplit(address if "://" in address else "//" + address)
    try:
        port = parts.port or DEFAULT_PORTS.get(parts.scheme)
    except ValueError:  # a port that is not a number: Ray's own error says so
        return None
    return (parts.hostname, port) if parts.hostname and port else None


def unreachable(host: str, port: int, timeout_s: float) -> Optional[str]:
    """Why no TCP connection to host:port opened within timeout_s; None when one did."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return None
    except socket.timeout:
        return "no answer to a TCP connect"
    except ConnectionRefusedError:
        return "connection refused"
    except socket.gaierror as e:
        return f"unknown host {host} ({e.strerror})"
    except OSError as e:
        return e.strerror or str(e)


def call_with_deadline(fn: Callable[[], T], timeout_s: float, message: str) -> T:
    """fn() in a daemon thread, and RunError(message) when it has not returned within timeout_s (the thread is left
    behind: Python cannot stop it; being a daemon it does not keep the process alive). fn's own exception is raised
    here."""
    box: Dict[str, Any] = {}

    def run() -> None:
        try:
            box["value"] = fn()
        except BaseException as e:  # handed to the caller, not printed by the thread
            box["error"] = e

    t = threading.Thread(target=run, name="embrl-deadline", daemon=True)
    t.start()
    t.join(timeout_s)
    if t.is_alive():
        raise RunError(message)
    if "error" in box:
        raise box["error"]
    return box["value"]


class _QuietThreadNote(logging.Filter):
    # ray.init off the main thread notes that it leaves SIGTERM alone: the CLI installs its own handler
    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith("SIGTERM handler is not set")


def probe(address: str, where: str, timeout_s: Optional[float] = None) -> None:
    """RunError(`where` and why) when nothing takes a TCP connection at the address within timeout_s (default
    PROBE_TIMEOUT_S, read at the call)."""
    timeout_s = PROBE_TIMEOUT_S if timeout_s is None else timeout_s
    hostport = endpoint(address)
    why = unreachable(*hostport, timeout_s) if hostport else None
    if why:
        raise RunError(f"{where} within {timeout_s:g} s: {why}")


def _join(ray: Any, address: str, source: str, runtime_env: Dict) -> None:
    where = f"no Ray cluster answered at {address} ({source})"
    probe(address, where)
    note = _QuietThreadNote()
    logging.getLogger("ray._private.worker").addFilter(note)
    try:
        call_with_deadline(lambda: ray.init(address=address, runtime_env=runtime_env, log_to_driver=True),
                           JOIN_TIMEOUT_S, f"{where} within {JOIN_TIMEOUT_S:g} s: ray.init did not connect")
    except RunError:
        raise
    except Exception as e:  # a token Ray refuses, a cluster of another version: one line, not a traceback
        raise RunError(f"could not join the Ray cluster at {address} ({source}): {type(e).__name__}: {e}") from e
    finally:
        logging.getLogger("ray._private.worker").removeFilter(note)


def init_ray(cfg: Any) -> bool:
    """Returns True when this call started the cluster (so the caller shuts it down). Joining an address
    (`resources.ray_address`, else RAY_ADDRESS) probes it first (PROBE_TIMEOUT_S) and gives ray.init
    JOIN_TIMEOUT_S: a dead or silent address is a RunError naming it."""
    bind_local_to_loopback(cfg)
    import ray

    if ray.is_initialized():
        return False
    address = cfg.resources.ray_address or os.environ.get("RAY_ADDRESS")
    runtime_env = {"env_vars": actor_env(cfg)}
    if address:
        # inside `ray job submit` the job's runtime env (launch/submit.py) and ours name the same variables
        os.environ.setdefault("RAY_OVERRIDE_JOB_RUNTIME_ENV", "1")
        _join(ray, address, "resources.ray_address" if cfg.resources.ray_address else "RAY_ADDRESS", runtime_env)
        return False
    from ray._private import ray_constants

    if ray_constants.ENABLE_RAY_CLUSTER:
        raise RuntimeError("a local Ray cluster would listen on every interface: `ray` was imported before "
                           "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 was set; call actors.cluster.bind_local_to_loopback "
                           "(or set the variable) before the first `import ray`")
    ray.init(num_cpus=cfg.resources.num_cpus, include_dashboard=False, _node_ip_address="127.0.0.1",
             runtime_env=runtime_env, log_to_driver=True, configure_logging=False)
    return True

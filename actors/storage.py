"""Storage a multi-node run needs (issue 45 item 2): the model, the dataset (its observation images), the output and
checkpoint directories are read and written by the driver, the engines and the learner ranks on their own nodes, so
they must name the same files on every node. A relative path resolves in each node's own copy of the job's working
directory (`ray job submit` unpacks it per node): refused. An absolute one must be on storage every node mounts:
the driver writes a token under the output and checkpoint directories and a task on every live node reads it back
(and finds the model and the dataset), before any actor starts."""

from __future__ import annotations

import os
import uuid
from typing import Any, Dict, List, Tuple

import ray
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

from embrl.errors import ConfigError, RunError

TOKEN = ".embrl-shared-storage-check"


def storage_paths(cfg: Any, model_path: str, ckpt_root: str) -> Dict[str, str]:
    """Config key -> the path every node must see. The dataset only when a role reads it (the offline reward's rows
    carry their images by path)."""
    out = {"model.path": model_path, "logging.output_dir": cfg.logging.output_dir,
           "checkpoint.save_dir": ckpt_root}
    if cfg.reward.mode != "online" and cfg.data.dataset_dir:
        out["data.dataset_dir"] = cfg.data.dataset_dir
    return out


def relative_keys(paths: Dict[str, str]) -> List[str]:
    return [k for k, v in paths.items() if v and not os.path.isabs(v)]


@ray.remote(num_cpus=0)
def _probe(paths: Dict[str, str], tokens: Dict[str, str], want: str) -> Tuple[str, List[str]]:
    """On one node: which keys it cannot see as the driver does (a token file with `want` in it, or the path)."""
    missing = [k for k, p in paths.items() if k not in tokens and not os.path.exists(p)]
    for key, path in tokens.items():
        try:
            with open(path) as f:
                if f.read() != want:
                    missing.append(key)
        except OSError:
            missing.append(key)
    return ray.util.get_node_ip_address(), missing


def check_shared_storage(cfg: Any, model_path: str, ckpt_root: str, timeout_s: float = 60.0) -> int:
    """RFT's paths (storage_paths); see check_paths."""
    return check_paths(storage_paths(cfg, model_path, ckpt_root), ("logging.output_dir", "checkpoint.save_dir"), timeout_s)


def check_paths(paths: Dict[str, str], writable: Tuple[str, ...], timeout_s: float = 60.0) -> int:
    """Raises ConfigError (relative paths) or RunError (a node that does not see the driver's files), naming the keys
    and the nodes; `writable` are directories the driver writes a token into. Returns the number of nodes checked
    (1: nothing to check)."""
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    if len(nodes) < 2:
        return len(nodes)
    rel = relative_keys(paths)
    if rel:
        raise ConfigError(f"this Ray cluster has {len(nodes)} nodes and each resolves a relative path in its own working "
                          f"directory: give {', '.join(f'{k!r} ({paths[k]})' for k in rel)} as absolute paths on storage "
                          "every node mounts (an NFS or a parallel file system)")
    want = uuid.uuid4().hex
    tokens = {key: os.path.join(paths[key], TOKEN) for key in writable}
    for key, path in tokens.items():
        os.makedirs(paths[key], exist_ok=True)
        with open(path, "w") as f:
            f.write(want)
    try:
        refs = [_probe.options(scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False)).remote(paths, tokens, want)
                for n in nodes]
        ready, pending = ray.wait(refs, num_returns=len(refs), timeout=timeout_s)
        if pending:
            raise RunError(f"{len(pending)} of {len(nodes)} nodes did not answer the shared-storage check within {timeout_s:g} s")
        bad = [(ip, keys) for ip, keys in ray.get(ready) if keys]
    finally:
        for path in tokens.values():
            try:
                os.remove(path)
            except OSError:
                pass
    if bad:
        detail = "; ".join(f"node {ip} does not see {', '.join(f'{k!r} ({paths[k]})' for k in keys)}" for ip, keys in bad)
        raise RunError(f"a multi-node run needs its files on storage every node mounts: {detail}")
    return len(nodes)

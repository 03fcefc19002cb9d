"""The actor learner as a group of N ranks (one Ray actor each), and the reference model."""

from __future__ import annotations

import os
import socket
import time
from typing import Any, Dict, List, Optional, Sequence, Tuple

import ray

from actors.cluster import set_actor_threads
from embrl.learner.batching import trained_tokens
from embrl.samples import Sample


class LearnerLost(RuntimeError):
    """A learner rank died (usually with its node): the group cannot go on without it."""


def free_port(host: str) -> int:
    """A port free on `host` of the node this runs on; the caller binds it right after (the usual small race)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def interface_of(ip: str) -> Optional[str]:
    """The network interface that holds `ip` on this machine, if any."""
    import psutil

    for name, addrs in psutil.net_if_addrs().items():
        if any(a.address == ip for a in addrs):
            return name
    return None


@ray.remote
class LearnerRank:
    """Created first, set up second: every rank must know rank 0's address and port before joining the group, and
    only rank 0's node knows its own address and which of its ports are free."""

    def __init__(self, cfg: Any, model_path: str, rank: int, world_size: int, total_steps: int,
                 learner_kwargs: Optional[Dict[str, Any]] = None):
        import torch

        set_actor_threads(cfg)
        torch.manual_seed(cfg.learner.seed + rank)
        self.args = (cfg, model_path, rank, world_size, total_steps)
        self.learner_kwargs = dict(learner_kwargs or {})  # SFT's freeze_language

    def load_started_at(self) -> float:
        return self.load_started

    def empty_cache(self) -> float:
        """Before colocated engines wake: the allocator's cached blocks go back to the device, so vLLM finds the
        memory the learner no longer uses. Returns when it happened (tests order it against the wake-up)."""
        import gc

        import torch

        gc.collect()
        if torch.cuda.is_available():
            torch.cuda.ipc_collect()  # IPC buckets an engine let go of after the learner released them
            torch.cuda.empty_cache()
        return time.time()

    def node_address(self) -> Tuple[str, int]:
        """This rank's node IP (as Ray knows it) and a port free there: the rendezvous of the learner group, and of
        the weight-sync group, which learner rank 0 binds."""
        ip = ray.util.get_node_ip_address()
        return ip, free_port(ip)

    def setup(self, master: Tuple[str, int]) -> Dict[str, str]:
        """Joins the process group at rank 0's `master` (address, port) and builds the learner; returns its node."""
        self.load_started = time.time()  # colocated: after every engine has sized its KV cache (driver start-up)
        cfg, model_path, rank, world_size, total_steps = self.args
        if world_size > 1 or cfg.learner.backend == "deepspeed":
            from embrl.learner.process_group import init_process_group

            addr, port = master
            # gloo picks its interface from the hostname, which often resolves to 127.0.0.1: peers on other nodes
            # would be told to connect to their own loopback. Use the interface of the address Ray knows this node by.
            ifname = interface_of(ray.util.get_node_ip_address())
            if ifname and "GLOO_SOCKET_IFNAME" not in os.environ:
                os.environ["GLOO_SOCKET_IFNAME"] = ifname
            os.environ.update(MASTER_ADDR=addr, MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world_size),
                              LOCAL_RANK="0" if not cfg.resources.use_gpu else os.environ.get("LOCAL_RANK", "0"))
            backend = "nccl" if cfg.resources.use_gpu else "gloo"
            init_process_group(backend, addr, port, rank, world_size)
        from embrl.learner.policy import PolicyLearner

        self.learner = PolicyLearner(model_path, cfg, rank, world_size, total_steps, "cuda" if cfg.resources.use_gpu else "cpu",
                                     **self.learner_kwargs)
        return {"ip": ray.util.get_node_ip_address(), "node_id": ray.get_runtime_context().get_node_id()}

    def logprobs(self, samples: Sequence[Sample], micro_batch_size: int, num_micro: Optional[int] = None) -> List[List[float]]:
        return self.learner.logprobs(samples, micro_batch_size, num_micro)

    def train_round(self, samples, old_logps, ref_logps, num_seqs: int, num_tokens: int, num_micro: Optional[int] = None,
                    weightless: bool = False) -> Dict[str, float]:
        return self.learner.train_round(samples, old_logps, ref_logps, num_seqs, num_tokens, num_micro, weightless)

    def trainable_state(self, rank0_only: bool = False) -> Optional[Dict[str, Any]]:
        """rank0_only: every rank gathers (ZeRO-3's gathers are collective) but only rank 0 sends the state back: a
        7B model's 15 GB, once into the driver, not once per rank."""
        keep = not rank0_only or self.learner.rank == 0
        state = self.learner.trainable_state(keep)
        return state if keep else None

    def checksum(self, trainable_only: bool = False) -> str:
        return self.learner.checksum(trainable_only)

    # weight-sync paths (embrl/learner/weight_sync.py): the same code on GPUs and on CPU, the transport swapped
    def init_weight_group(self, master_address: str, master_port: int, world_size: int) -> None:
        from embrl.learner.weight_sync import BroadcastGroup

        if self.learner.rank == 0:
            self.broadcaster = BroadcastGroup(master_address, master_port, 0, world_size, self.learner.device)

    def weight_meta(self) -> List[tuple]:
        """Names, dtypes and full shapes (ZeRO-3 partitions report their real shape as `ds_shape`; LoRA's merged
        weights their base's): read, never gathered, so any one rank may be asked."""
        return self.learner.sync_meta()

    def broadcast_weights(self) -> str:
        """Every rank walks the parameters (gathering ZeRO-3 shards is collective); rank 0 broadcasts and returns the
        fingerprint of what it sent."""
        from embrl.learner.weight_sync import send_params

        params = self.learner.sync_params()
        if self.learner.rank == 0:
            return send_params(self.broadcaster, params)
        for _ in params:
            pass
        return ""

    def ipc_plan(self, bucket_mib: float) -> Dict[str, Any]:
        """This rank's IPC buckets (`plan_buckets`; every rank plans the same ones from the same shapes)."""
        from embrl.learner.weight_sync import MIB, meta_bytes, plan_buckets

        meta = self.learner.sync_meta()
        self._ipc_buckets = [[meta[i] for i in b] for b in plan_buckets(meta, int(bucket_mib * MIB))]
        sizes = [sum(meta_bytes(m) for m in b) for b in self._ipc_buckets]
        return {"buckets": len(sizes), "largest_bytes": max(sizes, default=0), "total_bytes": sum(sizes)}

    def export_ipc(self, bucket: int) -> Dict[str, Any]:
        """Bucket `bucket` of this rank's parameters (gathered: collective under ZeRO-3, every rank exports the same
        bucket) behind the handle its colocated engine opens; kept until the next bucket or `release_ipc`."""
        from embrl.learner.weight_sync import IpcExport

        self.release_ipc()
        layout = self._ipc_buckets[bucket]
        self._ipc = IpcExport(self.learner.sync_params(only={m[0] for m in layout}), self.learner.device, layout)
        return {"handles": self._ipc.handles, "fingerprint": self._ipc.fingerprint.hexdigest()}

    def release_ipc(self) -> None:
        if getattr(self, "_ipc", None) is not None:
            self._ipc.release()
            self._ipc = None

    def trainable_fingerprint(self, bucketed: bool = False) -> str:
        """What a sync reports for these weights (`bucketed`: the IPC path's, over the buckets of its last plan)."""
        from embrl.learner.weight_sync import combine_fingerprints, fingerprint

        if bucketed:
            return combine_fingerprints([fingerprint(self.learner.sync_params(only={m[0] for m in b})) for b in self._ipc_buckets])
        return fingerprint(self.learner.sync_params())

    def frozen_checksum(self) -> str:
        return self.learner.frozen_checksum()

    def frozen_names(self) -> List[str]:
        return list(self.learner.frozen)

    # SFT on the group (actors/sft_group.py)
    def sft_round(self, micro, total: int, num_micro: int, weightless: bool) -> Dict[str, float]:
        return self.learner.sft_round(micro, total, num_micro, weightless)

    def sft_eval_sums(self, examples, micro_batch_size: int, num_micro: int, weightless: bool) -> Tuple[float, int]:
        return self.learner.sft_eval_sums(examples, micro_batch_size, num_micro, weightless)

    def save_model(self, out_dir: str, src_path: str) -> None:
        self.learner.save_model(out_dir, src_path)  # collective under ZeRO-3; rank 0 writes

    def step_count(self) -> int:
        return self.learner.step

    def parameter_counts(self) -> Tuple[int, int]:
        return self.learner.parameter_counts()

    def save(self, out_dir: str, src_path: str) -> None:
        self.learner.save_model(os.path.join(out_dir, "model"), src_path)  # collective under ZeRO-3; rank 0 writes
        self.learner.save_state(out_dir)

    def load_state(self, ckpt_dir: str) -> None:
        self.learner.load_state(ckpt_dir)


class LearnerGroup:
    """Starts the ranks (in a placement group when given) and fans work out to them. A rank that dies stops the
    group with LearnerLost naming the rank and its node, instead of leaving the others waiting in a collective."""

    def __init__(self, cfg: Any, model_path: str, total_steps: int, options: List[Dict[str, Any]],
                 learner_kwargs: Optional[Dict[str, Any]] = None):
        self.world_size = len(options)
        self.ranks = [LearnerRank.options(**options[r]).remote(cfg, model_path, r, self.world_size, total_steps, learner_kwargs)
                      for r in range(self.world_size)]
        master = self.ranks[0].node_address.remote()  # an ObjectRef: Ray hands its value to every setup call
        self._setup = [r.setup.remote(master) for r in self.ranks]

    def ready_refs(self):
        return list(self._setup)

    def _get(self, refs: List[Any]) -> List[Any]:
        """ray.get of one call per rank, failing as soon as any rank is lost (the others may wait on it forever)."""
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            try:
                ray.get(done[0])
            except ray.exceptions.RayActorError as e:
                r = refs.index(done[0])
                where = self.node_of(r)
                reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
                raise LearnerLost(f"learner rank {r} (node {where}) died: {reason}. A rank cannot be replaced mid-run; "
                                  f"bring the node back and rerun with checkpoint.resume=auto to continue from the last "
                                  f"checkpoint") from e
        return ray.get(refs)

    def _node(self, rank: int) -> Dict[str, str]:
        """The node rank `rank` reported when set up; the answer is small, so it stays with this process after the
        rank's node is gone."""
        try:
            return ray.get(self._setup[rank], timeout=5)
        except Exception:  # the rank died before it was set up
            return {"ip": "unknown", "node_id": ""}

    def node_of(self, rank: int) -> str:
        return self._node(rank)["ip"]

    def check_alive(self) -> None:
        """Raises LearnerLost when Ray has marked the node of any rank dead."""
        alive = {n["NodeID"] for n in ray.nodes() if n.get("Alive")}
        lost = [r for r in range(self.world_size) if self._node(r)["node_id"] not in alive]
        if lost:
            where = ", ".join(f"learner rank {r} (node {self.node_of(r)})" for r in lost)
            raise LearnerLost(f"lost {where}: Ray marked the node dead. A rank cannot be replaced mid-run; bring the "
                              f"node back and rerun with checkpoint.resume=auto to continue from the last checkpoint")

    def call_all(self, method: str, *args) -> List[Any]:
        return self._get([getattr(r, method).remote(*args) for r in self.ranks])

    def collective(self, method: str, *args) -> Any:
        """Calls a method on every rank (ZeRO-3 gathers are collective) and returns rank 0's answer."""
        return self.call_all(method, *args)[0]

    def shard(self, items: List[Any]) -> List[List[int]]:
        """Round-robin indices per rank; a rank left without any (fewer items than ranks) is lent item 0 and trains it
        with weight 0, since ZeRO-3's forwards are collective."""
        return [list(range(r, len(items), self.world_size)) or [0] for r in range(self.world_size)]

    def _num_micro(self, shards: List[List[int]], micro_batch_size: int) -> int:
        return max(-(-len(idx) // micro_batch_size) for idx in shards)

    def logprobs(self, samples: List[Sample], micro_batch_size: int) -> List[List[float]]:
        shards = self.shard(samples)
        n_mb = self._num_micro(shards, micro_batch_size)
        refs = [rank.logprobs.remote([samples[i] for i in idx], micro_batch_size, n_mb) for rank, idx in zip(self.ranks, shards)]
        return self._unshard(shards, self._get(refs), len(samples))

    def _unshard(self, shards: List[List[int]], per_rank: List[Any], n: int) -> List[Any]:
        """Per-rank lists (in each shard's order) back in the round's order; a lent rank's (None) is skipped."""
        out: List[Any] = [None] * n
        for r, (idx, res) in enumerate(zip(shards, per_rank)):
            if r < n and res is not None:  # rank r >= n was lent sample 0
                for i, v in zip(idx, res):
                    out[i] = v
        return out

    def train_round(self, samples: List[Sample], old: Optional[List[List[float]]], ref: Optional[List[List[float]]],
                    micro_batch_size: int) -> Dict[str, Any]:
        """`old` None: the ranks take the old log-probs from their training forward (one epoch) and the result carries
        them, in the samples' order, under "old_logps"."""
        from embrl.learner.stats import combine_ranks

        shards = self.shard(samples)
        lent = [r >= len(samples) for r in range(self.world_size)]
        n_mb = self._num_micro(shards, micro_batch_size)
        num_tokens = sum(trained_tokens(s) for s in samples)  # token-mean's global denominator
        refs = [rank.train_round.remote([samples[i] for i in idx], [old[i] for i in idx] if old is not None else None,
                                        [ref[i] for i in idx] if ref is not None else None,
                                        len(samples), num_tokens, n_mb, lent[r]) for r, (rank, idx) in enumerate(zip(self.ranks, shards))]
        results = self._get(refs)
        own = [r.pop("old_logps", None) for r in results]
        out: Dict[str, Any] = combine_ranks(results)
        if old is None:
            out["old_logps"] = self._unshard(shards, own, len(samples))
        return out


@ray.remote
class ReferenceModel:
    def __init__(self, cfg: Any, model_path: str):
        set_actor_threads(cfg)
        from embrl.learner.policy import LogProbModel

        self.model = LogProbModel(model_path, cfg.model, cfg.rollout.temperature, "cuda" if cfg.resources.use_gpu else "cpu",
                                  cfg.learner.share_prefix)

    def ready(self) -> bool:
        return True

    def logprobs(self, samples: Sequence[Sample], micro_batch_size: int) -> List[List[float]]:
        return self.model.logprobs(samples, micro_batch_size)

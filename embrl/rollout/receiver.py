"""The engine's side of every weight-sync transport, for backends whose model lives in this process (hf, mock):
the same receive functions the vLLM workers run (`embrl/rollout/vllm_worker.py`), over the device's transport."""

from __future__ import annotations

from typing import Any, Dict, List, Optional, Sequence, Tuple

import torch

from embrl.learner.weight_sync import BroadcastGroup, add_bucket, fingerprint, open_ipc, receive_params


class WeightReceiver:
    """Each path returns the fingerprint of the tensors that arrived (the driver compares it with the learner's)."""

    device: str = "cpu"
    version: int = 0
    received_fingerprint: str = ""

    def _load_named(self, named: List[Tuple[str, torch.Tensor]]) -> None:
        raise NotImplementedError

    def _held(self, names: List[str]) -> Optional[Dict[str, torch.Tensor]]:
        """The tensors the engine now holds under those names (None: it cannot tell, so what arrived must do)."""
        return None

    def _updated(self, version: int, fp: str, names: List[str]) -> str:
        fp = self._proof(fp, names)
        self.version = version
        self.received_fingerprint = fp
        return fp

    def _proof(self, fp: str, names: List[str]) -> str:
        held = self._held(names)
        if held is not None:  # prove the update landed: the digest of what is held, not of what arrived
            fp = fingerprint((n, held[n]) for n in names)
        return fp

    def load_weights(self, state: Dict[str, Any], version: int) -> str:
        """The object-store path: named CPU tensors."""
        self._check_awake("weights")
        self._load_named(list(state.items()))
        return self._updated(version, fingerprint(state.items()), list(state))

    def init_weight_group(self, master_address: str, master_port: int, rank_offset: int, world_size: int) -> None:
        self._group = BroadcastGroup(master_address, master_port, rank_offset, world_size, self.device)

    def receive_broadcast(self, meta: Sequence[tuple], version: int) -> str:
        self._check_awake("weights")
        fp = receive_params(self._group, meta, self.device, lambda n, t: self._load_named([(n, t)]))
        return self._updated(version, fp, [m[0] for m in meta])

    def receive_ipc(self, handles: Dict[str, Any], version: int, bucket: int = 0, buckets: int = 1) -> str:
        """Bucket `bucket` of `buckets` of an IPC sync: that bucket's fingerprint; after the last, the version is
        `version` and the answer the buckets' combined one."""
        self._check_awake("weights")
        names: List[str] = []

        def load(named):
            names.extend(n for n, _ in named)
            self._load_named(named)  # hf and mock copy what they load: the learner reuses the buffer

        fp = self._proof(open_ipc(handles, load), names)
        combined = add_bucket(self.__dict__.setdefault("_bucket_fps", []), fp, bucket, buckets)
        if combined is None:
            return fp
        self.version = version
        self.received_fingerprint = combined
        return combined


class SleepState:
    """Sleep mode (vLLM's `sleep`/`wake_up`, emulated where an engine has none): asleep, an engine refuses to
    generate or take weights until the driver wakes what that needs ("weights" for an update, then "kv_cache" for
    generation), so a colocated learner has the memory in between. `_offload` frees or restores the real memory."""

    asleep_tags: frozenset = frozenset()

    @property
    def asleep(self) -> bool:
        return bool(self.asleep_tags)

    def sleep(self) -> None:
        if not self.asleep_tags:
            self._offload(("weights", "kv_cache"), True)
            self.asleep_tags = frozenset(("weights", "kv_cache"))

    def wake_up(self, tags: Sequence[str] = ("weights", "kv_cache")) -> None:
        todo = [t for t in ("weights", "kv_cache") if t in tags and t in self.asleep_tags]  # weights before the cache
        if todo:
            self._offload(tuple(todo), False)
            self.asleep_tags = self.asleep_tags - frozenset(todo)

    def _offload(self, tags: Tuple[str, ...], to_host: bool) -> None:
        pass

    def _check_awake(self, need: str = "kv_cache") -> None:
        if need in self.asleep_tags or (need == "kv_cache" and self.asleep_tags):
            raise RuntimeError(f"the engine is asleep (rollout.enable_sleep): its {need} must be woken first")

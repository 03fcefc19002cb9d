"""What flows between the driver, the engines, the reward worker, the buffer and the learner: plain data (prompt
requests, samples, prompt groups, sampling settings, their seeds and the weights' checksum). Below both the engines
(embrl/rollout) and the learner (embrl/learner), which import it."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Any, Dict, Iterable, List, Optional, Tuple


@dataclass
class PromptRequest:
    """One prompt to be sampled n times (a prompt group never spans engines or policy versions)."""

    key: tuple  # (episode, position in the episode's order): the buffer's deterministic ordering
    uid: str  # the dataset row id
    message: str  # the chat rows as JSON (MM-Eureka `message` layout)
    label: List[str]
    n: int
    seed: int
    # online multi-turn rollouts (embrl/online.py): the exact token context to continue (prompt, earlier turns and
    # the environment's feedback), so the learner later scores the very tokens the engine conditioned on
    prompt_ids: Optional[List[int]] = None
    action_space: Optional[List[str]] = None  # the episode's actions, for engines that script plans (the mock)
    start: int = 0  # index of the first sample asked for: > 0 continues a group drawn in part (experimental.partial_group)

    @property
    def images(self) -> List[str]:
        import json

        out = []
        for turn in json.loads(self.message):
            content = turn.get("content")
            if isinstance(content, list):
                out += [c["image"] for c in content if isinstance(c, dict) and c.get("type") == "image" and c.get("image")]
        return out


@dataclass
class Sample:
    key: tuple
    uid: str
    index: int  # which of the group's n samples
    prompt_ids: List[int]
    response_ids: List[int]
    response_text: str
    engine_logprobs: List[float]
    policy_version: int
    engine_id: int
    label: List[str]
    images: List[str] = field(default_factory=list)
    finish_reason: str = "stop"
    # filled by the reward worker
    reward: float = 0.0
    format_reward: float = 0.0
    accuracy_reward: float = 0.0
    reason: str = ""
    advantage: float = 0.0
    # a multi-turn trajectory (embrl/multiturn.py): 1 on planner tokens (trained), 0 on environment feedback; None =
    # every response token is trained (the single-turn path)
    loss_mask: Optional[List[int]] = None
    episode: Optional[Dict[str, Any]] = None  # online rollouts: success, progress, per-turn format rewards, steps


@dataclass
class Group:
    key: tuple
    uid: str
    samples: List[Sample]
    metric: float = 0.0
    kept: bool = True

    @property
    def policy_version(self) -> int:
        versions = {s.policy_version for s in self.samples}
        if len(versions) != 1:
            raise ValueError(f"prompt group {self.uid} mixes policy versions {sorted(versions)}")
        return versions.pop()


@dataclass
class SamplingParams:
    temperature: float = 1.0
    top_p: float = 1.0
    top_k: int = -1
    max_new_tokens: int = 64
    json_schema: Optional[dict] = None  # guided decoding (hf engine; evaluation's eval.guided_json)


def sampling_seed(req: "PromptRequest") -> int:
    """The seed an engine samples a request with: a continuation (start > 0) gets its own, or it would redraw the
    group's first samples."""
    if not req.start:
        return req.seed
    return int.from_bytes(hashlib.sha256(f"{req.seed}:{req.start}".encode()).digest()[:4], "little")


def request_seed(base: int, uid: str, episode: int, version: int) -> int:
    """Sampling depends on (seed, prompt, episode, policy version) only: whichever engine serves it."""
    h = hashlib.sha256(f"{base}:{uid}:{episode}:{version}".encode()).digest()
    return int.from_bytes(h[:4], "little")


def tensor_checksum(state: Dict[str, Any]) -> str:
    """Order-independent digest of named tensors (to prove engines hold the learner's weights)."""
    return sorted_checksum((n, state[n]) for n in sorted(state))


def sorted_checksum(named: Iterable[Tuple[str, Any]]) -> str:
    """`tensor_checksum` from tensors arriving one at a time in name order (a ZeRO-3 learner gathers one parameter at
    a time to compute it); anything out of order is an error, since the digest would differ."""
    import torch

    h = hashlib.sha256()
    last = None
    for name, t in named:
        if last is not None and name <= last:
            raise ValueError(f"sorted_checksum: '{name}' arrived after '{last}' (names must come sorted, each once)")
        last = name
        t = t.detach().to(torch.float32).contiguous().cpu() if hasattr(t, "detach") else torch.as_tensor(t, dtype=torch.float32)
        h.update(name.encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()[:16]

"""The engines' interface; the plain data they exchange with the driver, the reward worker and the learner lives in
embrl/samples.py."""

from __future__ import annotations

from typing import Any, Dict, List, Protocol

from embrl.samples import Group, PromptRequest, SamplingParams


class RolloutBackend(Protocol):
    """What every engine (mock, hf, vllm) offers; the actor wraps one."""

    version: int

    def generate(self, requests: List[PromptRequest], params: SamplingParams, engine_id: int) -> List[Group]: ...

    def load_weights(self, state: Dict[str, Any], version: int) -> None: ...

    def weights_checksum(self) -> str: ...

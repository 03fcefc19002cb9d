"""An environment worker: a Ray actor holding symbolic EB-ALFRED (or EB-Habitat) episodes. It plays a whole group of one task
(plan -> execute until an action fails -> feedback -> replan) against one rollout engine, so every turn of the
group comes from that engine's current policy version; the loop itself is embrl/online.py."""

from __future__ import annotations

import os
from typing import Any, Dict

import ray

from embrl.samples import PromptRequest


@ray.remote
class EnvWorker:
    def __init__(self, cfg: Any, model_path: str, worker_id: int, tasks: Dict[str, Any]):
        import torch
        from transformers import AutoTokenizer

        from embrl.online import EpisodeRunner, Limits

        torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
        self.worker_id = worker_id
        # the policy's own tokenizer: feedback tokens and contexts are the ones the engine and the learner see
        self.runner = EpisodeRunner(AutoTokenizer.from_pretrained(model_path), tasks["episodes"], Limits.from_config(cfg),
                                    tasks["template"], tasks["examples"], tasks.get("eb_prompt"),
                                    tasks.get("prompt_actions", "all"), tasks.get("list_order", "id_first"))
        self.groups_played = 0

    def ready(self) -> int:
        return self.worker_id

    def rollout(self, req: PromptRequest, engine) -> Dict[str, Any]:
        """{"group", "stats"}; {"engine_lost": True} when the engine died mid-episode (the driver replaces it and
        sends the whole group again: a partly played group never leaves this worker)."""

        def generate(reqs):
            return ray.get(engine.generate.remote(reqs))

        try:
            group, stats = self.runner.run_group(req, generate)
        except ray.exceptions.RayActorError:
            return {"engine_lost": True}
        self.groups_played += 1
        return {"group": group, "stats": stats}

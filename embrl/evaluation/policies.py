"""Planners for the evaluator: the expert (proves the environment right), random (the floor), and a model
served by a rollout backend (hf locally, or Ray engines)."""

from __future__ import annotations

import json
import random
from typing import Any, List, Sequence

from embrl.samples import PromptRequest, SamplingParams


class ExpertPolicy:
    name = "expert"

    def plan(self, states: Sequence[Any]) -> List[str]:
        """The rest of the expert's plan from where the episode is (no replanning is ever needed if the env is right)."""
        out = []
        for st in states:
            done = sum(1 for h in st.history if h["success"])
            plan = [{"action_id": st.env.action_space.id_of(a), "action_name": a} for a in st.episode.expert_actions[done:]]
            out.append(json.dumps({"reasoning_and_reflection": "", "visual_state_description": "", "language_plan": "", "executable_plan": plan}))
        return out


class RandomPolicy:
    name = "random"

    def __init__(self, seed: int = 0, max_len: int = 5):
        self.rng = random.Random(seed)
        self.max_len = max_len

    def plan(self, states: Sequence[Any]) -> List[str]:
        out = []
        for st in states:
            n = len(st.env.action_space)
            ids = [self.rng.randrange(n) for _ in range(self.rng.randint(1, self.max_len))]
            plan = [{"action_id": i, "action_name": st.env.action_space.name_of(i)} for i in ids]
            out.append(json.dumps({"reasoning_and_reflection": "", "visual_state_description": "", "language_plan": "", "executable_plan": plan}))
        return out


class ModelPolicy:
    """Batched planning through any rollout backend's `generate` (greedy by default, as EmbodiedBench evaluates)."""

    name = "model"

    def __init__(self, generate_fn, params: SamplingParams, seed: int = 0):
        self.generate_fn = generate_fn  # List[PromptRequest] -> List[Group]
        self.params = params
        self.seed = seed

    def plan(self, states: Sequence[Any]) -> List[str]:
        reqs = [PromptRequest((i,), st.key, st.message(), [], 1, self.seed + i) for i, st in enumerate(states)]
        groups = self.generate_fn(reqs, self.params)
        return [g.samples[0].response_text for g in groups]

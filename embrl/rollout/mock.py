"""A test double for the *model*: a scripted planner whose outputs are valid or broken JSON plans with a
controllable per-prompt accuracy and latency. Token ids are real (the policy's tokenizer); logprobs are made up."""

from __future__ import annotations

import hashlib
import json
import random
import time
from typing import Any, Dict, List

from embrl.actions import ActionSpace, rft225
from embrl.rollout.receiver import SleepState, WeightReceiver
from embrl.samples import Group, PromptRequest, Sample, SamplingParams, tensor_checksum


def tokenizer_json(model_path: str) -> str:
    """The policy's tokenizer as transformers builds it (v5 rebuilds some pipelines, Qwen2's among them, instead of
    reading tokenizer.json as written), serialized: `bare_tokenizer` makes the same tokenizer without transformers."""
    from transformers import AutoTokenizer

    return AutoTokenizer.from_pretrained(model_path).backend_tokenizer.to_str()


def bare_tokenizer(serialized: str):
    """A `tokenizers.Tokenizer` from `tokenizer_json`: the ids of transformers' tokenizer, without importing
    transformers, which is most of a mock engine's start (~4 s of CPU on this machine, against 0.07 s)."""
    from tokenizers import Tokenizer

    return Tokenizer.from_str(serialized)


def text_prompt(message: str) -> str:
    """The prompt's text parts (the mock sees no image)."""
    parts = []
    for turn in json.loads(message):
        content = turn.get("content")
        if isinstance(content, str):
            parts.append(content)
        else:
            parts += [c.get("text", "") for c in content if isinstance(c, dict) and c.get("type") == "text"]
    return "\n".join(parts)


def prompt_accuracy(uid: str, base: float, spread: float, learn_rate: float, version: int) -> float:
    u = int(hashlib.md5(uid.encode()).hexdigest()[:8], 16) / 0xFFFFFFFF
    return min(1.0, max(0.0, base + spread * (2 * u - 1) + learn_rate * version))


class MockBackend(WeightReceiver, SleepState):
    prompt_tokens = 96  # the prompt's tail (instruction and history); the learner trains on these ids

    def __init__(self, mock_cfg: Any, tokenizer=None, action_space=None):
        self.cfg = mock_cfg
        # transformers' tokenizer or a bare `tokenizers.Tokenizer` (bare_tokenizer): encoded through the latter either way
        self.tokenizer = getattr(tokenizer, "backend_tokenizer", tokenizer)
        self.space = action_space or rft225()
        self.version = 0
        self._weights: Dict[str, Any] = {}
        self.calls = 0

    def _plan(self, label: List[str], acc: float, rng: random.Random, space=None) -> List[dict]:
        space = space or self.space
        plan, on_track = [], True
        for gold in label:
            if on_track and rng.random() < acc:
                name = gold
            else:
                on_track = False
                name = space.actions[rng.randrange(len(space))]
            plan.append({"action_id": space.id_of(name) if name in space else 0, "action_name": name})
        return plan

    def _response(self, label: List[str], acc: float, rng: random.Random, space=None) -> str:
        if rng.random() < self.cfg.format_error_rate:
            return '{"reasoning_and_reflection": "I will'
        obj = {
            "reasoning_and_reflection": "The remaining steps follow from the history.",
            "visual_state_description": "A room.",
            "language_plan": "Carry on with the task.",
            "executable_plan": self._plan(label, acc, rng, space),
        }
        return json.dumps(obj)

    def _encode(self, text: str) -> List[int]:
        if self.tokenizer is None:
            return list(range(1, 1 + max(1, len(text) // 4)))
        return self.tokenizer.encode(text, add_special_tokens=False).ids

    def generate(self, requests: List[PromptRequest], params: SamplingParams, engine_id: int) -> List[Group]:
        self._check_awake()
        self.calls += 1
        groups, tokens = [], 0
        for req in requests:
            rng = random.Random(req.seed)
            acc = prompt_accuracy(req.uid, self.cfg.accuracy, self.cfg.per_prompt_spread, self.cfg.learn_rate, self.version)
            # an online turn brings its exact context and the episode's own action list (ids differ per scene)
            prompt_ids = list(req.prompt_ids) if req.prompt_ids is not None else self._encode(text_prompt(req.message))[-self.prompt_tokens:]
            space = ActionSpace("episode", list(req.action_space)) if req.action_space else None
            for _ in range(req.start):  # a continuation replays the draws of the group's first samples: its samples are
                self._response(req.label, acc, rng, space)  # those of an undivided group (experimental.partial_group)
            samples = []
            for i in range(req.start, req.start + req.n):
                text = self._response(req.label, acc, rng, space)
                ids = self._encode(text)[: params.max_new_tokens]
                tokens += len(ids)
                samples.append(Sample(req.key, req.uid, i, prompt_ids, ids, text, [-1.0] * len(ids), self.version, engine_id, list(req.label), []))
            groups.append(Group(req.key, req.uid, samples))
        self._wait_latency(engine_id, tokens)
        return groups

    def latency(self, engine_id: int, tokens: int) -> float:
        """The latency model: a base plus a per-token cost, times the straggler factor on a seeded share of calls."""
        delay = self.cfg.latency_base_s + self.cfg.latency_per_token_s * tokens
        if self.cfg.straggler_prob > 0 and random.Random(hash((engine_id, self.calls))).random() < self.cfg.straggler_prob:
            delay *= self.cfg.straggler_factor
        return delay

    def _wait_latency(self, engine_id: int, tokens: int) -> None:
        delay = self.latency(engine_id, tokens)
        if delay > 0:
            time.sleep(delay)

    def _load_named(self, named: List[tuple]) -> None:
        # a test double of the model: it keeps what it received, so the checksum proves which weights arrived
        self._weights.update((n, t.detach().cpu().clone()) for n, t in named)

    def _held(self, names: List[str]) -> Dict[str, Any]:
        return {n: self._weights[n] for n in names}

    def weights_checksum(self) -> str:
        return tensor_checksum(self._weights) if self._weights else "initial"

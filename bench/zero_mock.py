"""A mock engine that costs nothing but the framework's own work, for the overhead benchmark only.

The test double in embrl/rollout/mock.py builds a JSON plan and runs the tokenizer for every sample, CPU work that a
real engine does on its own side; timing orchestration through it mixes the two. This one answers every request with
one of two fixed responses (ids made once, copied per sample so the object store moves what a real answer weighs)
and keeps the mock's latency model, so "driver + actors + transfer + scoring" is all that is left to measure.

Installed in Ray's workers through `worker_process_setup_hook` (see `runtime_env`): the engine actor then builds
this class wherever it asks embrl.rollout.mock for MockBackend, and embrl itself is left unchanged.
"""

from __future__ import annotations

import json
from typing import List

from embrl.rollout.mock import MockBackend
from embrl.samples import Group, PromptRequest, Sample, SamplingParams


class ZeroCostMock(MockBackend):
    def __init__(self, mock_cfg, tokenizer=None, action_space=None):
        super().__init__(mock_cfg, None, action_space)  # no tokenizer: nothing is encoded per sample
        names = self.space.actions[:4]
        plan = [{"action_id": self.space.id_of(n), "action_name": n} for n in names]
        good = json.dumps({"reasoning_and_reflection": "The remaining steps follow from the history.", "visual_state_description": "A room.",
                           "language_plan": "Carry on with the task.", "executable_plan": plan})
        # two answers so groups have a reward spread (scoring and the filter then do their usual work)
        self._answers = [(t, list(range(1, 1 + len(t) // 4))) for t in (good, good[: len(good) // 2])]
        self._prompt_ids = list(range(1, 1 + self.prompt_tokens))

    def generate(self, requests: List[PromptRequest], params: SamplingParams, engine_id: int) -> List[Group]:
        groups, tokens = self.answer(requests, params, engine_id)
        self._wait_latency(engine_id, tokens)  # the mock's latency model, unchanged
        return groups

    def answer(self, requests: List[PromptRequest], params: SamplingParams, engine_id: int):
        """The groups and their token count, without the wait."""
        self._check_awake()
        self.calls += 1
        groups, tokens = [], 0
        for req in requests:
            prompt_ids = list(self._prompt_ids)  # shared by the group's samples, as the real mock's are
            samples = []
            for i in range(req.start, req.start + req.n):
                text, ids = self._answers[(req.seed + i) % 3 == 0]
                ids = ids[: params.max_new_tokens]
                tokens += len(ids)
                samples.append(Sample(req.key, req.uid, i, prompt_ids, list(ids), text, [-1.0] * len(ids), self.version, engine_id, list(req.label), []))
            groups.append(Group(req.key, req.uid, samples))
        return groups, tokens


def install() -> None:
    """Ray worker setup hook: engines built after this get ZeroCostMock for `rollout.backend=mock`."""
    import embrl.rollout.mock as mock

    mock.MockBackend = ZeroCostMock

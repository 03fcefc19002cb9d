"""How a generation round hands prompts to engines (actors/rounds.py): a vLLM engine gets its share of the round in
one call (vLLM batches a call's sequences itself), the hf and mock engines one micro-batch per call; a lost call's
prompts go back to the front; no prompt is sent twice or dropped. A fake pool (no Ray): only the dispatch is tested."""

import os
from collections import Counter
from types import SimpleNamespace

import pytest

from actors.rounds import BarrierRound
from embrl.config import load_config
from embrl.samples import PromptRequest
from tests.conftest import CONFIGS


class Pool:
    def __init__(self, engines):
        self.engines, self.calls = list(range(engines)), []
        self.inflight = Counter()

    def free(self, depth=1):
        return [i for i in self.engines if self.inflight[i] < depth]

    def usable(self):
        return list(self.engines)

    def generate(self, i, chunk, owner):
        self.inflight[i] += 1
        self.calls.append((i, [p.key for p in chunk]))

    def finish(self, i):
        self.inflight[i] -= 1


def _round(backend, n_prompts, mb=2):
    cfg = load_config(os.path.join(CONFIGS, "test_cpu.yaml"), [f"rollout.backend={backend}", f"rollout.micro_rollout_batch_size={mb}"])
    prompts = [PromptRequest((k,), f"u{k}", "[]", [], 8, k) for k in range(n_prompts)]
    return BarrierRound(cfg, None, prompts)


def test_vllm_engines_get_the_round_split_evenly_in_one_call_each():
    job, pool = _round("vllm", 17), Pool(3)
    job.dispatch(pool)
    assert [len(c) for _, c in pool.calls] == [6, 6, 5] and [i for i, _ in pool.calls] == [0, 1, 2]
    assert sorted(k for _, c in pool.calls for k in c) == [(k,) for k in range(17)] and job.queue == []


def test_hf_and_mock_engines_take_one_micro_batch_per_call():
    for backend in ("hf", "mock"):
        job, pool = _round(backend, 9), Pool(2)
        job.dispatch(pool)
        assert [len(c) for _, c in pool.calls] == [2, 2] and sum(map(len, job.queue)) == 5


def test_a_lost_vllm_call_goes_whole_to_the_next_free_engine_and_work_arriving_mid_round_is_shared():
    job, pool = _round("vllm", 8), Pool(2)
    job.dispatch(pool)
    lost = SimpleNamespace(work=[PromptRequest(k, "u", "[]", [], 8, 0) for k in pool.calls[0][1]])
    pool.finish(0)
    job.on_lost(lost)  # engine 0 died with its 4 prompts: engine 0's replacement (free) takes them all
    job.dispatch(pool)
    assert pool.calls[-1] == (0, [(0,), (1,), (2,), (3,)]) and job.calls == 2 and job.queue == []
    # a round's second part (partial groups' rests) with both engines free: split between them
    pool.finish(0), pool.finish(1)
    job.queue = [[PromptRequest((k,), "u", "[]", [], 4, 4) for k in range(10, 15)]]
    job.dispatch(pool)
    assert [len(c) for _, c in pool.calls[-2:]] == [3, 2]


@pytest.mark.parametrize("n,engines", [(1, 4), (4, 4), (5, 2), (64, 8)])
def test_every_prompt_is_sent_once(n, engines):
    job, pool = _round("vllm", n), Pool(engines)
    job.dispatch(pool)
    sent = [k for _, c in pool.calls for k in c]
    assert sorted(sent) == [(k,) for k in range(n)] and len(pool.calls) == min(n, engines)

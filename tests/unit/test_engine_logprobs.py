"""The engines' log-prob convention: the log-probability of each token under the distribution it was drawn from
(temperature, then top-k, then top-p, renormalised), the same on the hf engine and on vLLM (`logprobs_mode=
processed_logprobs`). The learner's policy log-probs are temperature-scaled only, so TIS weights pi_old / mu compare
the policy with the real behaviour distribution. And the hf engine samples with the configured parameters only."""

import json

import pytest
import torch

from embrl.config import load_config
from embrl.loss import token_logprobs
from embrl.models.tiny import build_tiny_model
from embrl.rollout.processed import processed_logprobs
from embrl.samples import PromptRequest, SamplingParams
from tests.conftest import SUBSET_TRAIN


@pytest.fixture(scope="module")
def penalised_model(tmp_path_factory):
    """A tiny model whose checkpoint carries a repetition penalty and a top_k, as Qwen instruct checkpoints do."""
    from transformers import GenerationConfig

    d = str(tmp_path_factory.mktemp("m"))
    build_tiny_model("qwen2", d, load_config(None).model.tiny, SUBSET_TRAIN)
    gc = GenerationConfig.from_pretrained(d)
    gc.repetition_penalty, gc.top_k, gc.do_sample = 3.0, 5, True
    gc.save_pretrained(d)
    return d


def _req(n=4, seed=3):
    msg = json.dumps([{"role": "user", "content": [{"type": "text", "text": "Put a clean mug in the coffee machine."}]}])
    return PromptRequest((0, 0), "u", msg, ["find a Mug"], n, seed)


def _logits(model, s):
    ids = torch.tensor([s.prompt_ids + s.response_ids])
    with torch.no_grad():
        out = model(input_ids=ids).logits[0]
    return out[len(s.prompt_ids) - 1: len(ids[0]) - 1], torch.tensor(s.response_ids)


@pytest.mark.parametrize("temperature,top_p", [(0.7, 0.9), (0.7, 1.0), (1.0, 1.0)])
def test_hf_engine_logprobs_are_the_sampling_distributions(penalised_model, temperature, top_p):
    from embrl.rollout.hf import HFBackend

    eng = HFBackend(penalised_model, load_config(None, ["model.kind=qwen2"]).model)
    (g,) = eng.generate([_req()], SamplingParams(temperature, top_p, -1, 24), 0)
    assert eng.banned  # the tiny tokenizer has the vision placeholders: the engine samples around them
    for s in g.samples:
        logits, toks = _logits(eng.model, s)
        logits[:, eng.banned] = float("-inf")  # the distribution the engine draws from never holds them
        want = processed_logprobs(logits, toks, temperature, top_p, -1)
        assert torch.isfinite(want).all()  # every sampled token lies inside the nucleus it was drawn from
        assert torch.tensor(s.engine_logprobs, dtype=torch.float64) == pytest.approx(want, abs=2e-4)
        policy = token_logprobs(logits.unsqueeze(0), toks.unsqueeze(0), temperature)[0].double()
        if top_p == 1.0:
            assert torch.tensor(s.engine_logprobs, dtype=torch.float64) == pytest.approx(policy, abs=2e-4)  # TIS weight 1
        else:
            assert (torch.tensor(s.engine_logprobs, dtype=torch.float64) >= policy - 1e-5).all()  # renormalised over the nucleus


def test_hf_greedy_fills_every_sample_of_the_group(penalised_model):
    from embrl.rollout.hf import HFBackend

    eng = HFBackend(penalised_model, load_config(None, ["model.kind=qwen2"]).model)
    (g,) = eng.generate([_req(n=3)], SamplingParams(0.0, 1.0, -1, 8), 0)
    assert [s.index for s in g.samples] == [0, 1, 2] and len({tuple(s.response_ids) for s in g.samples}) == 1
    groups = eng.generate([_req(n=2), _req(n=2, seed=4)], SamplingParams(0.0, 1.0, -1, 8), 0)  # the batched greedy path
    assert [len(g.samples) for g in groups] == [2, 2]


def test_greedy_batch_with_its_static_cache_decodes_what_each_prompt_decodes_alone(tmp_path):
    """Evaluation plans many episodes in one left-padded greedy batch on a static KV cache (the dynamic cache's
    per-step concatenation was 39% of an evaluation); every prompt gets the tokens it gets alone, unpadded."""
    from embrl.rollout.hf import HFBackend

    d = str(tmp_path / "m")
    build_tiny_model("qwen2", d, load_config(None).model.tiny, SUBSET_TRAIN)
    eng = HFBackend(d, load_config(None, ["model.kind=qwen2"]).model)
    tasks = ["Put a clean mug in the coffee machine.", "Cool an apple.", "Look at the remote control under the light of a tall lamp."]
    reqs = [PromptRequest((0, i), f"u{i}", json.dumps([{"role": "user", "content": [{"type": "text", "text": t * (i + 1)}]}]), ["x"], 1, 0)
            for i, t in enumerate(tasks)]
    greedy = SamplingParams(0.0, 1.0, -1, 24)
    batch = eng.generate(reqs, greedy, 0)
    assert len({len(g.samples[0].prompt_ids) for g in batch}) == 3  # three lengths: the batch is padded
    for req, g in zip(reqs, batch):
        (alone,) = eng.generate([req], greedy, 0)
        assert g.samples[0].response_ids == alone.samples[0].response_ids and len(alone.samples[0].response_ids) > 0

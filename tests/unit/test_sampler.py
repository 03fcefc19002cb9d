"""The hf engine's batched sampler: one decode loop for every request of a call, each request's draws from its own
seed, so a request samples what it samples alone; tokens drawn from the processed distribution, with its log-probs."""

import json

import pytest
import torch

from embrl.config import load_config
from embrl.models.tiny import build_tiny_model
from embrl.rollout.processed import processed_log_softmax, processed_logprobs
from embrl.rollout.sampler import _draw, sample_requests
from embrl.samples import PromptRequest, SamplingParams
from tests.conftest import SUBSET_TRAIN


@pytest.fixture(scope="module")
def engine(tmp_path_factory):
    from embrl.rollout.hf import HFBackend

    d = str(tmp_path_factory.mktemp("m"))
    build_tiny_model("qwen2", d, load_config(None).model.tiny, SUBSET_TRAIN)
    return HFBackend(d, load_config(None, ["model.kind=qwen2"]).model)


def _msg(text):
    return json.dumps([{"role": "user", "content": [{"type": "text", "text": text}]}])


TASKS = ["Put a clean mug in the coffee machine.", "Heat a potato.", "Put two pencils in a drawer, then turn on the lamp by the bed.", "Cool an apple."]


def test_a_request_samples_in_a_batch_what_it_samples_alone(engine):
    reqs = [PromptRequest((i,), f"u{i}", _msg(t), [], n, 11 + i) for i, (t, n) in enumerate(zip(TASKS, (4, 2, 3, 1)))]
    reqs.append(PromptRequest((9,), "u9", _msg(TASKS[0]), [], 2, 11, start=4))  # a group's continuation: its own seed
    params = SamplingParams(1.0, 1.0, -1, 24)
    batch = engine.generate(reqs, params, 0)
    assert [len(g.samples) for g in batch] == [4, 2, 3, 1, 2]
    assert [s.index for s in batch[4].samples] == [4, 5]
    for req, g in zip(reqs, batch):
        (alone,) = engine.generate([req], params, 0)
        for a, b in zip(alone.samples, g.samples):
            assert a.response_ids == b.response_ids and a.prompt_ids == b.prompt_ids and a.finish_reason == b.finish_reason
            assert a.engine_logprobs == pytest.approx(b.engine_logprobs, abs=1e-4)
    # the continuation does not redraw the group's first samples; the samples of a group differ from each other
    assert batch[4].samples[0].response_ids != batch[0].samples[0].response_ids
    assert len({tuple(s.response_ids) for s in batch[0].samples}) > 1


def test_rows_that_stop_leave_the_batch_and_the_rest_decode_unchanged(engine):
    prompts = [engine.model.config.vocab_size // 2 + k for k in range(3)]
    prompts = [[5, 6, 7, p] for p in prompts] + [[8, 9]]
    eos = list(range(0, engine.model.config.vocab_size, 7))  # a seventh of the vocabulary stops a row: lengths vary
    common = dict(temperature=1.0, top_p=1.0, top_k=-1, max_new_tokens=30, eos=eos, pad_id=engine.tok.pad_token_id)
    batch = sample_requests(engine.model, prompts, [3, 3, 3, 2], [1, 2, 3, 4], **common)
    lengths = {len(d.ids) for g in batch for d in g}
    assert len(lengths) > 2  # rows stopped at different steps
    for p, s, g in zip(prompts, [1, 2, 3, 4], batch):
        (alone,) = sample_requests(engine.model, [p], [len(g)], [s], **common)
        for a, d in zip(alone, g):
            assert a.ids == d.ids and a.finish == d.finish
            stops = [i for i, t in enumerate(d.ids) if t in eos]
            assert (stops == [len(d.ids) - 1] and d.finish == "stop") or (not stops and d.finish == "length" and len(d.ids) == 30)
            full = torch.tensor([p + d.ids])
            with torch.no_grad():
                logits = engine.model(input_ids=full).logits[0, len(p) - 1: -1]
            want = processed_logprobs(logits, torch.tensor(d.ids), 1.0, 1.0, -1)
            assert torch.tensor(d.logprobs, dtype=torch.float64) == pytest.approx(want, abs=2e-4)


@pytest.mark.parametrize("temperature,top_p,top_k", [(0.7, 0.9, -1), (1.0, 1.0, 5), (0.5, 0.8, 20)])
def test_draws_come_from_the_processed_distribution(temperature, top_p, top_k):
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(1, 50, generator=g) * 2
    lp = processed_log_softmax(logits, temperature, top_p, top_k)
    ref = processed_logprobs(logits.expand(50, -1), torch.arange(50), temperature, top_p, top_k)
    assert lp[0].double().exp() == pytest.approx(ref.exp(), abs=1e-6)
    n = 40_000
    toks = _draw(lp.expand(n, -1), torch.rand(n, generator=g))
    freq = torch.bincount(toks, minlength=50).double() / n
    p = ref.exp()
    assert (freq[p == 0] == 0).all()  # nothing outside the top-k / nucleus is ever drawn
    assert (freq - p).abs().max() < 0.012


def test_share_prompt_off_prefills_every_sample_and_draws_the_same(engine):
    prompts = [engine.tok(t)["input_ids"] for t in TASKS[:2]]
    common = dict(temperature=1.0, top_p=1.0, top_k=-1, max_new_tokens=16, eos=engine.eos, pad_id=engine.tok.pad_token_id)
    rows = []
    hook = engine.model.register_forward_pre_hook(lambda m, a, kw: rows.append(tuple(kw["input_ids"].shape)), with_kwargs=True)
    try:
        shared = sample_requests(engine.model, prompts, [4, 4], [3, 4], share_prompt=True, **common)
        first_shared = rows[0]
        rows.clear()
        plain = sample_requests(engine.model, prompts, [4, 4], [3, 4], share_prompt=False, **common)
    finally:
        hook.remove()
    assert first_shared == (1, len(prompts[0]) - 1) and rows[0] == (4, len(prompts[0]))  # each prompt alone: no padding
    assert [[d.ids for d in g] for g in shared] == [[d.ids for d in g] for g in plain]


def test_the_cpu_grouped_head_attention_gives_sdpas_logits_on_a_padded_batch(tmp_path):
    from embrl.models.attention import NAME, use_cpu_gqa_sdpa
    from embrl.models.tiny import load_model

    d = str(tmp_path / "m")
    build_tiny_model("qwen2", d, load_config(None).model.tiny, SUBSET_TRAIN)
    model = load_model(d, "float32", "sdpa").eval()
    assert model.config.num_key_value_heads < model.config.num_attention_heads  # grouped heads: the case it changes
    ids = torch.randint(5, 500, (3, 40))
    mask = torch.ones_like(ids)
    mask[0, :13], mask[2, :27] = 0, 0  # left padding
    with torch.no_grad():
        want = model(input_ids=ids, attention_mask=mask).logits
        assert use_cpu_gqa_sdpa(model) and model.config._attn_implementation == NAME
        got = model(input_ids=ids, attention_mask=mask).logits
    real = mask.bool()
    assert torch.allclose(got[real], want[real], atol=1e-5)
    eager = load_model(d, "float32", "eager")
    assert not use_cpu_gqa_sdpa(eager)  # only sdpa models switch

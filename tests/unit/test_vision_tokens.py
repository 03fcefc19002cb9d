"""The vision placeholders (<|image_pad|>, <|vision_start|>, ...) never come out of an engine, and a response that
holds one anyway is read as text by the learner. Before, the tiny model sampled <|image_pad|> at step 4 of every
`embrl dry-run rft.max_steps=5` and the learner's processor counted it as a 65th image token for 64 features."""

import json

import pytest
import torch
from PIL import Image

from embrl.config import load_config
from embrl.gpucheck import learner_cfg, vl_message
from embrl.learner.batching import collate
from embrl.learner.policy import LogProbModel, PolicyLearner
from embrl.loss import token_logprobs
from embrl.models.processor import IMAGE_PAD, VISION_TOKENS, load_processor, tokenizer_of, vision_token_ids
from embrl.models.tiny import build_tiny_model
from embrl.rollout.hf import HFBackend, prompt_inputs
from embrl.samples import PromptRequest, Sample, SamplingParams
from tests.conftest import SUBSET_TRAIN


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    root = tmp_path_factory.mktemp("m")
    tiny = load_config(None).model.tiny
    build_tiny_model("qwen2", str(root / "text"), tiny, SUBSET_TRAIN)
    build_tiny_model("qwen2_5_vl", str(root / "vl"), tiny, SUBSET_TRAIN)
    image = str(root / "frame.png")
    Image.new("RGB", (112, 112), (120, 60, 30)).save(image)
    return {"text": str(root / "text"), "vl": str(root / "vl"), "image": image}


def _favour(model, ids, by=60.0):
    """Pushes the given ids to the top of every distribution the model produces (a policy that has drifted there)."""
    def hook(module, inputs, out):
        out = out.clone()
        out[..., ids] += by
        return out
    return model.lm_head.register_forward_hook(hook)


def _text_req(i, n=4):
    msg = json.dumps([{"role": "user", "content": [{"type": "text", "text": f"Put a clean mug in the coffee machine {i}."}]}])
    return PromptRequest((0, i), f"u{i}", msg, ["find a Mug"], n, 3 + i)


def _emitted(groups, banned):
    return sum(t in banned for g in groups for s in g.samples for t in s.response_ids)


@pytest.mark.parametrize("path", ["batched sampling", "greedy batch"])
def test_hf_engine_never_emits_a_vision_token_even_when_the_policy_favours_it(models, path):
    eng = HFBackend(models["text"], load_config(None, ["model.kind=qwen2"]).model)
    banned = vision_token_ids(eng.tok)
    assert len(banned) == len(VISION_TOKENS)
    params = {"batched sampling": SamplingParams(1.0, 1.0, -1, 12), "greedy batch": SamplingParams(0.0, 1.0, -1, 12)}[path]
    reqs = [_text_req(0), _text_req(1)]
    handle = _favour(eng.model, banned)
    try:
        eng.banned = []  # the test can fail: unbanned, the favoured placeholders are what the engine emits
        assert _emitted(eng.generate(reqs, params, 0), set(banned)) > 0
        eng.banned = banned
        groups = eng.generate(reqs, params, 0)
    finally:
        handle.remove()
    assert _emitted(groups, set(banned)) == 0
    assert all(len(s.response_ids) > 0 for g in groups for s in g.samples)


def test_vl_engine_with_an_image_never_emits_a_vision_token(models):
    eng = HFBackend(models["vl"], load_config(None).model)
    req = PromptRequest((0, 0), "u", vl_message(models["image"]), ["find a Mug"], 3, 5)
    banned = eng.banned
    handle = _favour(eng.model, banned)
    try:
        eng.banned = []  # unbanned, the favoured placeholders come out: the check below can fail
        (g,) = eng.generate([req], SamplingParams(1.0, 1.0, -1, 10), 0)
        assert _emitted([g], set(banned)) > 0
        eng.banned = banned
        (g,) = eng.generate([req], SamplingParams(1.0, 1.0, -1, 10), 0)  # images: the per-request generate path
    finally:
        handle.remove()
    assert _emitted([g], set(banned)) == 0 and all(len(s.engine_logprobs) == len(s.response_ids) for s in g.samples)


def test_banned_logprobs_are_the_softmax_over_the_other_tokens():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 5, 50, generator=g, requires_grad=True)
    tokens = torch.randint(5, 50, (2, 5), generator=g)
    banned = torch.tensor([0, 3, 4])
    got = token_logprobs(logits, tokens, 0.7, banned)
    masked = logits.detach().clone()
    masked[..., banned] = float("-inf")
    want = token_logprobs(masked, tokens, 0.7)
    assert torch.allclose(got, want, atol=1e-6)
    assert not torch.allclose(got, token_logprobs(logits, tokens, 0.7), atol=1e-4)  # the renormalisation is visible
    got.sum().backward()
    assert torch.isfinite(logits.grad).all()


def test_learner_trains_on_a_response_holding_image_tokens(models):
    cfg = learner_cfg("float32")
    proc = load_processor(models["vl"], cfg.model)
    tok = tokenizer_of(proc)
    pad_tok = tok.convert_tokens_to_ids(IMAGE_PAD)
    prompt = prompt_inputs(proc, vl_message(models["image"]))["input_ids"][0].tolist()
    g = torch.Generator().manual_seed(1)
    samples = []
    for i in range(4):
        resp = torch.randint(20, 1500, (10,), generator=g).tolist()
        if i % 2 == 0:
            resp[3] = resp[7] = pad_tok  # what an engine without the ban sampled at step 4 of the dry run
        s = Sample((0, 0), "u", i, prompt, resp, "", [], 0, 0, [], [models["image"]])
        s.advantage = [1.0, -1.0, 0.5, -0.5][i]
        samples.append(s)
    learner = PolicyLearner(models["vl"], cfg)
    assert pad_tok in learner.banned
    batch = collate(samples, learner.proc, learner.pad_id, banned=learner.banned)
    resp_cols = batch["input_ids"][0, len(prompt):]
    assert int((resp_cols == pad_tok).sum()) == 0  # read as text: no longer an image placeholder
    assert not bool(batch["response_mask"][0, len(prompt) - 1 + 3]) and bool(batch["response_mask"][0, len(prompt) - 1 + 2])
    old = learner.logprobs(samples, 2)
    assert all(len(o) == 10 and all(torch.isfinite(torch.tensor(o))) for o in old)
    ref = LogProbModel(models["vl"], cfg.model, 0.7).logprobs(samples, 4)
    for a, b in zip(old, ref):  # the reference (same initial weights) reads them the same way
        assert a == pytest.approx(b, abs=1e-5)
    stats = learner.train_round(samples, old, None, len(samples), sum(len(s.response_ids) for s in samples))
    assert stats["grad_norm"] > 0 and torch.isfinite(torch.tensor(stats["grad_norm"]))

"""The learner on plain data: length-grouped micro-batches give the same update; old log-probs equal the
learner's own; the feeder's skip of filtered prompts."""

import copy
import random

import pytest
import torch

from embrl.config import load_config
from embrl.data.feeder import PromptFeeder
from embrl.learner.policy import PolicyLearner
from embrl.learner.stats import finalize
from embrl.models.tiny import build_tiny_model
from embrl.samples import Sample
from tests.conftest import SUBSET_TRAIN


@pytest.fixture(scope="module")
def text_model(tmp_path_factory):
    d = str(tmp_path_factory.mktemp("m"))
    build_tiny_model("qwen2", d, load_config(None).model.tiny, SUBSET_TRAIN)
    return d


def _samples(n=12, seed=0, prompt_max=60, response_max=40):
    rng = random.Random(seed)
    out = []
    for i in range(n):
        p = [rng.randrange(20, 2000) for _ in range(rng.randrange(5, prompt_max))]
        r = [rng.randrange(20, 2000) for _ in range(rng.randrange(2, response_max))]
        s = Sample((0, i), f"u{i // 4}", i % 4, p, r, "", [], 0, 0, [])
        s.advantage = rng.uniform(-1, 1)
        out.append(s)
    return out


def _cfg(**kw):
    over = ["learner.backend=torch", "learner.num_gpus_per_node=1", "rft.train_batch_size=12", "rft.micro_train_batch_size=4",
            "rollout.n_samples_per_prompt=4", "learner.learning_rate=1e-3", "learner.lr_scheduler=constant"]
    return load_config(None, over + [f"{k}={v}" for k, v in kw.items()])


def test_length_grouping_changes_padding_not_the_update(text_model):
    samples = _samples()
    results = []
    for grouping in (False, True):
        torch.manual_seed(0)
        lr = PolicyLearner(text_model, _cfg(**{"rft.length_grouping": grouping}))
        # plain SGD, so the weights move by exactly lr x gradient (Adam's first step would amplify float noise)
        lr.optimizer = torch.optim.SGD([p for p in lr.model.parameters() if p.requires_grad], lr=1.0)
        old = lr.logprobs(samples, 4)
        stats = lr.train_round(samples, old, None, len(samples), sum(len(s.response_ids) for s in samples))
        results.append((stats, {n: p.detach().clone() for n, p in lr.model.named_parameters()}))
    (a, wa), (b, wb) = results
    assert a["grad_norm"] == pytest.approx(b["grad_norm"], rel=1e-5)
    assert all(torch.allclose(wa[k], wb[k], atol=1e-6) for k in wa)


def test_old_logprobs_are_the_learners_own_and_independent_of_batching(text_model):
    samples = _samples(8, 1)
    lr = PolicyLearner(text_model, _cfg())
    one = lr.logprobs(samples, 1)
    four = lr.logprobs(samples, 4)
    for x, y, s in zip(one, four, samples):
        assert len(x) == len(s.response_ids) and x == pytest.approx(y, abs=1e-5)


@pytest.mark.parametrize("loss_agg", ["seq-mean-token-mean", "token-mean"])
def test_old_logprobs_from_the_training_forward_give_the_separate_passs_update(text_model, loss_agg):
    samples = _samples(12, 2)
    for s in samples:
        s.engine_logprobs = [-1.0] * len(s.response_ids)  # TIS reads the old log-probs too
    results = []
    for from_train in (False, True):
        torch.manual_seed(0)
        lr = PolicyLearner(text_model, _cfg(**{"rft.loss_agg": loss_agg, "rft.importance_correction": "tis"}))
        lr.optimizer = torch.optim.SGD([p for p in lr.model.parameters() if p.requires_grad], lr=1.0)
        passed = lr.logprobs(samples, 4)
        stats = lr.train_round(samples, None if from_train else passed, None, len(samples), sum(len(s.response_ids) for s in samples))
        results.append((passed, stats, {n: p.detach().clone() for n, p in lr.model.named_parameters()}))
    (passed, a, wa), (_, b, wb) = results
    assert "old_logps" not in a
    got = b.pop("old_logps")  # in the samples' order, each response's tokens
    a, b = finalize(a), finalize(b)
    for x, y in zip(got, passed):
        assert x == pytest.approx(y, abs=1e-5)
    assert b["ratio_mean"] == 1.0 and b["clip_fraction"] == 0.0 and b["approx_kl"] == 0.0
    assert a["policy_loss"] == pytest.approx(b["policy_loss"], abs=1e-6)
    assert a["is_weight_mean"] == pytest.approx(b["is_weight_mean"], rel=1e-5)
    assert a["grad_norm"] == pytest.approx(b["grad_norm"], rel=1e-5) and a["grad_norm"] > 0
    assert all(torch.allclose(wa[k], wb[k], atol=1e-6) for k in wa)


def test_old_logprobs_from_the_training_forward_refuse_several_epochs(text_model):
    lr = PolicyLearner(text_model, _cfg(**{"rft.max_epochs": 2}))
    with pytest.raises(ValueError, match="rft.max_epochs"):
        lr.train_round(_samples(4), None, None, 4, 40)


def test_feeder_sends_every_prompt_once_an_episode_in_a_seeded_order_and_resumes_where_it_stopped():
    rows = [{"id": f"p{i}", "message": "[]", "label": ["goto bed"]} for i in range(5)]
    f = PromptFeeder(rows, batch_size=2, episodes=3, n_samples=2, seed=7, rollout_seed=0)
    first = [(r.key, r.uid, r.seed) for r in f.next_batch(0) + f.next_batch(0)]
    state = copy.deepcopy(f.state_dict())
    rest = [(r.key, r.uid, r.seed) for _ in range(6) for r in f.next_batch(0)]
    assert f.exhausted and f.next_batch(0) == []
    everything = first + rest
    for e in range(3):  # an episode boundary inside a batch: each episode still holds every prompt exactly once
        assert sorted(u for k, u, _ in everything if k[0] == e) == [f"p{i}" for i in range(5)]
    orders = [[u for k, u, _ in everything if k[0] == e] for e in range(3)]
    assert orders[0] != orders[1] or orders[1] != orders[2]  # reshuffled per episode (seeded)
    g = PromptFeeder(rows, batch_size=2, episodes=3, n_samples=2, seed=7, rollout_seed=0)
    g.load_state_dict(state)
    assert [(r.key, r.uid, r.seed) for _ in range(6) for r in g.next_batch(0)] == rest  # same prompts, keys and seeds


def test_windowed_unmasked_logprobs_equal_the_full_masked_forward(text_model):
    from embrl.learner.batching import collate, response_start
    from embrl.loss import token_logprobs

    samples = _samples(8, 2)
    assert response_start(samples) > 3  # the window really skips prompt positions
    lr = PolicyLearner(text_model, _cfg())
    got = lr.logprobs(samples, 8)
    batch = collate(samples, lr.proc, lr.pad_id, keep_mask=True, banned=lr.banned)
    assert "attention_mask" in batch and "attention_mask" not in collate(samples, lr.proc, lr.pad_id)
    with torch.no_grad():
        lr.model.eval()
        logits = lr.model(input_ids=batch["input_ids"], attention_mask=batch["attention_mask"]).logits[:, :-1]
        full = token_logprobs(logits, batch["input_ids"][:, 1:], banned=torch.tensor(lr.banned))  # as the learner reads them
    for i, (s, lp) in enumerate(zip(samples, got)):
        p = len(s.prompt_ids)
        assert lp == pytest.approx(full[i, p - 1: p - 1 + len(s.response_ids)].tolist(), abs=1e-5)


def _shared_prefix_samples(n=6, prefix=80, seed=2):
    """Rows that open with the same tokens (the system text / a group's prompt), then differ in length."""
    rng = random.Random(seed)
    head = [rng.randrange(20, 2000) for _ in range(prefix)]
    out = []
    for i in range(n):
        p = head + [rng.randrange(20, 2000) for _ in range(rng.randrange(0, 30))]
        r = [rng.randrange(20, 2000) for _ in range(rng.randrange(2, 40))]
        s = Sample((0, i), f"u{i // 3}", i % 3, p, r, "", [], 0, 0, [])
        s.advantage = rng.uniform(-1, 1)
        out.append(s)
    return out


def test_shared_prefix_forward_gives_the_plain_logits_and_gradients(text_model):
    from embrl.learner.batching import collate, response_start
    from embrl.learner.prefix import MIN_SHARED_PREFIX, forward_logits, shared_prefix_len

    samples = _shared_prefix_samples()
    lr = PolicyLearner(text_model, _cfg())
    batch, start = collate(samples, lr.proc, lr.pad_id), response_start(samples)
    assert shared_prefix_len(batch["input_ids"]) >= 80 and start >= 80 > MIN_SHARED_PREFIX
    grads = []
    for share in (False, True):
        lr.model.zero_grad()
        rows = []
        hook = lr.model.register_forward_pre_hook(lambda m, a, kw: rows.append(tuple(kw["input_ids"].shape)), with_kwargs=True)
        logits = forward_logits(lr.model, batch, "cpu", start, share_prefix=share)
        hook.remove()
        P = min(shared_prefix_len(batch["input_ids"]), start)
        T = batch["input_ids"].shape[1]
        assert rows == ([(1, P), (len(samples), T - P)] if share else [(len(samples), T)])  # the prefix ran once, for one row
        w = torch.randn(logits.shape, generator=torch.Generator().manual_seed(0))
        (logits * w).sum().backward()
        grads.append((logits.detach(), {n: p.grad.clone() for n, p in lr.model.named_parameters() if p.grad is not None}))
    (la, ga), (lb, gb) = grads
    assert la.shape == lb.shape and torch.allclose(la, lb, atol=1e-4, rtol=1e-4)
    assert ga.keys() == gb.keys()
    assert max(float((ga[k] - gb[k]).norm() / ga[k].norm().clamp_min(1e-12)) for k in ga) < 1e-5  # float32 sums in another order


def test_shared_prefix_changes_cost_not_the_update(text_model):
    samples = _shared_prefix_samples(8, seed=3)
    results = []
    for share in (False, True):
        torch.manual_seed(0)
        lr = PolicyLearner(text_model, _cfg(**{"learner.share_prefix": share, "rft.train_batch_size": 8}))
        lr.optimizer = torch.optim.SGD([p for p in lr.model.parameters() if p.requires_grad], lr=1.0)
        old = lr.logprobs(samples, 4)
        stats = lr.train_round(samples, old, None, len(samples), sum(len(s.response_ids) for s in samples))
        results.append((old, stats, {n: p.detach().clone() for n, p in lr.model.named_parameters()}))
    (oa, a, wa), (ob, b, wb) = results
    assert all(x == pytest.approx(y, abs=1e-5) for x, y in zip(oa, ob))
    assert a["grad_norm"] == pytest.approx(b["grad_norm"], rel=1e-4)
    assert all(torch.allclose(wa[k], wb[k], atol=1e-5) for k in wa)

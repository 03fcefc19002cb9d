"""The asynchronous (one-step off-policy) mode: round k+1 is generated while round k trains. Real Ray, buffer,
learner and weight sync with mock engines; the accounting must stay exact and the staleness bound must hold."""

import pytest

from actors.driver import RFTDriver
from tests.integration.conftest import mock_cfg
from tests.integration.test_rft_loop import _run

pytestmark = pytest.mark.ray

ASYNC = ("rft.async_rollout=true", "rft.max_steps=5", "rollout.mock.latency_base_s=0.2", "rollout.mock.learn_rate=0.02",
         "rft.max_generation_rounds=6", "checkpoint.save_final=false")


def _accounting(s):
    c = s["counters"]
    left = s["buffer_left"]
    # every generated sample was scored, and every scored one was filtered out, trained, dropped as stale or is still waiting
    assert c["samples_generated"] == c["samples_scored"]
    assert c["samples_scored"] == (c["samples_scored"] - c["samples_kept"]) + c["samples_trained"] + c.get("samples_stale_dropped", 0) + left
    keys = [tuple(g["key"]) for g in s["trained_groups"]]
    assert len(keys) == len(set(keys))  # no group trained twice
    assert c["samples_trained"] == sum(g["samples"] for g in s["trained_groups"])


def test_async_overlaps_generation_with_training_and_keeps_exact_accounting(ray_cluster, shared_models, tmp_path):
    s = _run(mock_cfg(tmp_path, shared_models, *ASYNC), keep_buffer=True)
    assert s["steps"] == 5 and set(s["engine_versions"]) == {5}
    _accounting(s)
    lags = [(g["step"] - 1) - g["version"] for g in s["trained_groups"]]
    assert max(lags) <= 1  # the bound (rft.max_staleness=1)
    # from step 2 on the learner trains on the round generated while it trained the previous one: policy k-1
    assert all(lag == 1 for g, lag in zip(s["trained_groups"], lags) if g["step"] >= 2)
    gens = [t for t in s["timeline"] if t["phase"] == "generate"]
    trains = [t for t in s["timeline"] if t["phase"] == "train"]
    assert len(trains) == 5 and len(gens) == 5
    for k in range(4):  # generation of round k+2 started before training of round k+1 ended: they overlapped
        nxt = gens[k + 1]
        assert nxt["start"] < trains[k]["end"] and nxt["version"] == trains[k]["version"]
    assert all(h["buffer/staleness_max"] <= 1 for h in s["history"])


def test_async_generates_nothing_past_a_spent_generation_budget(ray_cluster, shared_models, tmp_path):
    """rft.max_generated_tokens in async mode: the round that spends the budget trains, and no next round is prefetched
    (it would be generation the count never sees)."""
    s = _run(mock_cfg(tmp_path, shared_models, *ASYNC, "rft.max_generated_tokens=1"), keep_buffer=True)
    assert s["steps"] == 1 and s["budget_spent"]
    assert len([t for t in s["timeline"] if t["phase"] == "generate"]) == 1
    assert s["counters"]["tokens_generated"] == s["history"][-1]["rollout/generated_tokens"] > 0
    _accounting(s)


def test_staleness_bound_drops_leftover_groups(ray_cluster, shared_models, tmp_path):
    # a wide-open filter and rounds larger than the training batch leave groups behind; one policy version later
    # they are too old for max_staleness=1 and must be dropped, counted, never trained
    s = _run(mock_cfg(tmp_path, shared_models, *ASYNC, "filter.enabled=false", "rft.rollout_batch_size=6"), keep_buffer=True)
    _accounting(s)
    assert s["counters"]["samples_stale_dropped"] > 0
    assert all((g["step"] - 1) - g["version"] <= 1 for g in s["trained_groups"])


class StopAfterTwo(RFTDriver):
    """Like SIGTERM after step 2: the run finishes the step (and the round it was generating) and checkpoints."""

    def train_step(self):
        m = super().train_step()
        if self.step == 2:
            self.stop_requested = True
        return m


def test_async_resume_after_a_stop_reproduces_the_uninterrupted_run(ray_cluster, shared_models, tmp_path):
    common = ("rft.async_rollout=true", "rollout.mock.learn_rate=0.02", "checkpoint.save_steps=100", "rft.max_steps=4")
    full = _run(mock_cfg(tmp_path / "a", shared_models, *common))
    first = _run(mock_cfg(tmp_path / "b", shared_models, *common), driver_cls=StopAfterTwo)
    assert first["steps"] == 2 and first["checkpoint"].endswith("step_000002")
    resumed = _run(mock_cfg(tmp_path / "b", shared_models, *common, "checkpoint.resume=auto"))
    keys = ("train/reward", "train/accuracy_rewards_original", "train/grad_norm", "filter/pass_rate", "buffer/staleness_mean")
    assert len(resumed["history"]) == 2 and resumed["history"][0]["buffer/staleness_mean"] > 0  # the saved prefetch was used
    for x, y in zip(full["history"][2:], resumed["history"]):
        for k in keys:
            assert (k in x) == (k in y) and x.get(k, 0.0) == pytest.approx(y.get(k, 0.0), rel=1e-6, abs=1e-9), k
    assert full["after"] == resumed["after"]


def test_importance_correction_weights_the_update(ray_cluster, shared_models, tmp_path):
    # the mock's engine log-probs are -1 per token while the random-weight learner gives about -log(V): every weight
    # pi_old / pi_engine is far below 1, and with a cap below all of them every token is weighted by the cap, which
    # scales the (pre-clipping) gradient by exactly the cap
    one = ("rft.max_steps=1", "checkpoint.save_final=false")
    plain = _run(mock_cfg(tmp_path / "a", shared_models, *one))["history"][0]
    tis = _run(mock_cfg(tmp_path / "b", shared_models, *one, "rft.importance_correction=tis", "rft.tis_cap=2.0"))["history"][0]
    capped = _run(mock_cfg(tmp_path / "c", shared_models, *one, "rft.importance_correction=tis", "rft.tis_cap=1e-6"))["history"][0]
    assert plain["train/is_weight_mean"] == 1.0 and plain["train/is_capped_fraction"] == 0.0
    assert 0 < tis["train/is_weight_mean"] < 0.05 and tis["train/is_capped_fraction"] == 0.0
    assert tis["train/grad_norm"] < 0.1 * plain["train/grad_norm"]
    assert capped["train/is_capped_fraction"] == 1.0 and capped["train/is_weight_mean"] == pytest.approx(1e-6)
    assert capped["train/grad_norm"] == pytest.approx(1e-6 * plain["train/grad_norm"], rel=1e-3)
    assert capped["train/reward"] == plain["train/reward"]  # the same samples: only the update differs

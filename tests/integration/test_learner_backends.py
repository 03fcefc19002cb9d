"""The learner's data-parallel paths agree: plain torch on 1 rank, torch on 2 ranks (gloo all-reduce) and
DeepSpeed ZeRO-3 on 2 ranks (gloo) train the same round to the same numbers."""

import pytest
import ray

from actors.driver import RFTDriver
from tests.integration.conftest import mock_cfg

pytestmark = [pytest.mark.ray, pytest.mark.slow]


def _history(tmp, shared, *extra):
    d = RFTDriver(mock_cfg(tmp, shared, "rft.max_steps=2", "filter.enabled=false", *extra))
    d.start()
    try:
        d.run()
        return d.history, ray.get([e.weights_checksum.remote() for e in d.engines])
    finally:
        d.shutdown()


def test_torch_ddp_and_zero3_match_single_rank(ray_cluster, shared_models, tmp_path):
    ref, _ = _history(tmp_path / "a", shared_models)
    ddp, _ = _history(tmp_path / "b", shared_models, "learner.num_gpus_per_node=2")
    z3, z3_engines = _history(tmp_path / "c", shared_models, "learner.backend=deepspeed", "learner.zero_stage=3", "learner.num_gpus_per_node=2")
    for other in (ddp, z3):
        for a, b in zip(ref, other):
            for k in ("train/grad_norm", "train/entropy", "train/reward", "train/accuracy_rewards_original"):
                assert (k in a) == (k in b) and a.get(k, 0.0) == pytest.approx(b.get(k, 0.0), rel=1e-4, abs=1e-6), k
    assert len(set(z3_engines)) == 1  # every engine got the same (gathered) weights


def test_zero3_ranks_with_unequal_shards_run_equal_forwards(ray_cluster, shared_models, tmp_path):
    """A partial round (one generation round of one 3-sample group, the cap reached before the round of 6 filled) on 2
    ranks with micro-batch 1: rank 0 has 2 micro-batches and rank 1 one. ZeRO-3's forwards gather collectively, so
    rank 1 repeats its micro-batch with weight 0; before, the round hung in the all-gather. The update equals one torch
    rank's on the same round."""
    import threading

    out = {}

    def run():
        out["z3"] = _history(tmp_path / "z3", shared_models, "learner.backend=deepspeed", "learner.zero_stage=3", "learner.num_gpus_per_node=2",
                             *UNEQUAL)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(timeout=600)
    assert not t.is_alive(), "ZeRO-3 ranks with unequal shards hung"
    ref, _ = _history(tmp_path / "ref", shared_models, *UNEQUAL)
    assert len(ref) == 2 and all(h["buffer/groups_trained"] == 1 for h in ref)  # 3 samples a round, not 6
    for a, b in zip(ref, out["z3"][0]):
        assert a["train/grad_norm"] == pytest.approx(b["train/grad_norm"], rel=1e-4)
        assert a["train/policy_loss"] == pytest.approx(b["train/policy_loss"], rel=1e-4, abs=1e-7)


UNEQUAL = ["rollout.n_samples_per_prompt=3", "rft.rollout_batch_size=1", "rft.train_batch_size=6", "rft.micro_train_batch_size=1",
           "rollout.micro_rollout_batch_size=1", "rft.max_generation_rounds=1"]


def test_old_logprobs_from_the_training_forward_come_back_in_the_samples_order_from_every_rank(ray_cluster, shared_models, tmp_path):
    """rft.old_logprobs=auto on 2 ranks: each rank's training forward gives its shard's old log-probs; the group puts
    them back in the round's order, equal to the separate pass's, with unequal shards (5 samples, micro-batch 2: rank 1
    repeats a micro-batch with weight 0) and a lent rank (1 sample)."""
    import random

    from embrl.samples import Sample

    rng = random.Random(0)

    def samples(n):
        out = []
        for i in range(n):
            s = Sample((0, i), f"u{i // 2}", i % 2, [rng.randrange(20, 2000) for _ in range(rng.randrange(5, 40))],
                       [rng.randrange(20, 2000) for _ in range(rng.randrange(2, 30))], "", [], 0, 0, [])
            s.advantage = rng.uniform(-1, 1)
            out.append(s)
        return out

    d = RFTDriver(mock_cfg(tmp_path, shared_models, "learner.num_gpus_per_node=2", "filter.enabled=false"))
    d.start()
    try:
        assert d.old_from_train()
        for n in (5, 1):
            ss = samples(n)
            passed = d.learner.logprobs(ss, 2)
            stats = d.learner.train_round(ss, None, None, 2)
            got = stats.pop("old_logps")
            assert len(got) == n and all(len(g) == len(s.response_ids) for g, s in zip(got, ss))
            for g, p in zip(got, passed):
                assert g == pytest.approx(p, abs=1e-5)
            assert stats["ratio_mean"] == 1.0 and stats["grad_norm"] > 0
    finally:
        d.shutdown()


def test_a_run_with_the_old_logprob_pass_trains_what_auto_trains(ray_cluster, shared_models, tmp_path):
    auto, _ = _history(tmp_path / "auto", shared_models)
    passed, _ = _history(tmp_path / "pass", shared_models, "rft.old_logprobs=pass")
    for a, b in zip(auto, passed):
        assert a["train/reward"] == b["train/reward"]  # the same samples
        for k in ("train/grad_norm", "train/policy_loss", "rollout/logprob_mismatch", "train/entropy"):
            assert a[k] == pytest.approx(b[k], rel=1e-4, abs=1e-6), k
        assert a["train/ratio_mean"] == 1.0 and b["train/ratio_mean"] == pytest.approx(1.0, abs=1e-5)

"""The RFT loop on a real local Ray cluster with mock engines (a double for the model only): Ray, the buffer,
the learner, the reward/filter worker, weight sync and checkpoints are real."""

import json
import os

import pytest
import ray

from actors.driver import FilterStarvation, RFTDriver
from tests.integration.conftest import mock_cfg

pytestmark = pytest.mark.ray


def _run(cfg, keep_buffer=False, driver_cls=RFTDriver):
    d = driver_cls(cfg)
    d.start()
    try:
        before = ray.get(d.learner.ranks[0].checksum.remote())
        summary = d.run()
        summary["before"] = before
        summary["after"] = ray.get(d.learner.ranks[0].checksum.remote())
        summary["learner_trainable"] = ray.get(d.learner.ranks[0].checksum.remote(True))
        summary["engine_versions"] = ray.get([e.version.remote() for e in d.engines])
        summary["engine_checksums"] = ray.get([e.weights_checksum.remote() for e in d.engines])
        summary["history"] = d.history
        summary["trained_groups"] = d.trained_groups
        summary["has_reference"] = d.reference is not None
        summary["timeline"] = d.timeline
        if keep_buffer:
            summary["buffer_left"] = ray.get(d.buffer.num_samples.remote())
        return summary
    finally:
        d.shutdown()


def test_mock_loop_filters_trains_and_syncs(ray_cluster, shared_models, tmp_path):
    cfg = mock_cfg(tmp_path, shared_models, "rft.max_steps=3", "filter.lower=0.25", "filter.upper=0.75")
    s = _run(cfg)
    assert s["steps"] == 3 and s["policy_version"] == 3
    c = s["counters"]
    assert c["groups_kept"] < c["groups_scored"]  # the filter did drop groups in this run...
    assert all(0.25 <= g["metric"] <= 0.75 for g in s["trained_groups"])  # ...and none of them reached the learner
    assert c["groups_trained"] == len(s["trained_groups"]) and c["samples_trained"] == 3 * 16
    assert s["before"] != s["after"]  # the learner's weights changed
    assert s["engine_versions"] == [3, 3] and set(s["engine_checksums"]) == {s["learner_trainable"]}
    assert not s["has_reference"] and all(h["train/kl"] == 0.0 for h in s["history"])
    assert all(g["version"] == g["step"] - 1 or g["version"] < g["step"] for g in s["trained_groups"])
    h = s["history"][0]
    for tag in ("train/reward", "train/accuracy_rewards", "train/accuracy_rewards_original", "train/format_rewards", "train/response_length",
                "train/total_length", "train/policy_loss", "train/kl", "train/actor_lr", "filter/pass_rate", "time/generate", "perf/samples_per_s"):
        assert tag in h
    rows = [json.loads(x) for x in open(os.path.join(cfg.logging.output_dir, "metrics.jsonl"))]
    assert [r["step"] for r in rows] == [1, 2, 3]


def test_reference_and_kl_when_beta_positive(ray_cluster, shared_models, tmp_path):
    cfg = mock_cfg(tmp_path, shared_models, "rft.max_steps=3", "rft.init_kl_coef=0.1", "filter.enabled=false")
    s = _run(cfg)
    assert s["has_reference"]
    kl = [h["train/kl"] for h in s["history"]]
    assert kl[0] == pytest.approx(0.0, abs=1e-7)  # step 1: the policy is still the reference
    assert kl[-1] > 1e-6  # later: the reference's log-probs differ from the updated policy's
    # unfiltered, one round (8 groups) feeds two steps of 4: the second generates nothing and logs no mean over
    # generated samples instead of a false 0
    assert [h["filter/groups_scored"] for h in s["history"]] == [8, 0, 8]
    assert ["train/accuracy_rewards_original" in h for h in s["history"]] == [True, False, True]
    assert ["filter/pass_rate" in h for h in s["history"]] == [True, False, True]
    # every generated token counted once: steps 1 and 2 trained exactly round 1's 32 samples
    spent = [h["rollout/generated_tokens"] for h in s["history"]]
    assert spent[0] == spent[1] == round(16 * (s["history"][0]["train/response_length"] + s["history"][1]["train/response_length"]))
    assert spent[2] > spent[1] and s["counters"]["tokens_generated"] == spent[2] and not s["budget_spent"]

    # rft.max_generated_tokens one over round 1's: the run goes on through step 2 (served from the buffer) and stops
    # after step 3, whose round reached it
    b = _run(mock_cfg(tmp_path / "budget", shared_models, "rft.max_steps=6", "filter.enabled=false", f"rft.max_generated_tokens={spent[0] + 1}"))
    assert b["steps"] == 3 and b["budget_spent"] and [h["rollout/generated_tokens"] for h in b["history"]][:2] == spent[:2]
    assert b["counters"]["tokens_generated"] >= spent[0] + 1


def test_filter_starvation_is_a_clear_error(ray_cluster, shared_models, tmp_path):
    cfg = mock_cfg(tmp_path, shared_models, "rft.max_steps=2", "filter.lower=1.0", "filter.upper=1.0", "rollout.mock.accuracy=0.0",
                   "rollout.mock.per_prompt_spread=0.0", "rft.max_generation_rounds=2")
    d = RFTDriver(cfg)
    d.start()
    try:
        with pytest.raises(FilterStarvation, match="kept 0 of 16 prompt groups in 2 generation rounds") as err:
            d.run()
        assert err.value.step == 1  # the step that found nothing to train on
        assert err.value.generated_tokens == d.counters["tokens_generated"] > 0  # what the starved run spent
    finally:
        d.shutdown()


def test_resume_reproduces_the_uninterrupted_run(ray_cluster, shared_models, tmp_path):
    full = _run(mock_cfg(tmp_path / "a", shared_models, "rft.max_steps=4", "checkpoint.save_steps=2"))
    first = _run(mock_cfg(tmp_path / "b", shared_models, "rft.max_steps=2", "checkpoint.save_steps=2"))
    assert first["checkpoint"].endswith("step_000002")
    resumed = _run(mock_cfg(tmp_path / "b", shared_models, "rft.max_steps=4", "checkpoint.save_steps=2", "checkpoint.resume=auto"))
    assert resumed["steps"] == 4
    keys = ("train/reward", "train/accuracy_rewards_original", "train/grad_norm", "train/entropy", "train/policy_loss", "filter/pass_rate")
    a = [{k: h[k] for k in keys if k in h} for h in full["history"][2:]]
    b = [{k: h[k] for k in keys if k in h} for h in resumed["history"]]
    assert len(b) == 2
    for x, y in zip(a, b):
        for k in keys:
            assert (k in x) == (k in y) and x.get(k, 0.0) == pytest.approx(y.get(k, 0.0), rel=1e-6, abs=1e-9), k
    assert full["after"] == resumed["after"]  # bit-identical weights at the end
    # the generated-token count survives the checkpoint: what the resumed run adds brings it to the uninterrupted total
    assert resumed["counters"]["tokens_generated"] == full["counters"]["tokens_generated"] > first["counters"]["tokens_generated"] > 0


def test_checkpoint_is_atomic_and_loads_with_transformers(ray_cluster, shared_models, tmp_path):
    from transformers import AutoModelForCausalLM

    s = _run(mock_cfg(tmp_path, shared_models, "rft.max_steps=2", "checkpoint.save_steps=1", "checkpoint.max_keep=1"))
    root = os.path.dirname(s["checkpoint"])
    assert sorted(os.listdir(root)) == ["step_000002"]  # pruned to max_keep, no temporary left
    ck = s["checkpoint"]
    assert os.path.isfile(os.path.join(ck, "COMPLETE")) and os.path.isfile(os.path.join(ck, "driver_state.json"))
    model = AutoModelForCausalLM.from_pretrained(os.path.join(ck, "model"))
    assert model.config.model_type == "qwen2"
    # a half-written checkpoint (no COMPLETE marker) is never taken by resume=auto
    os.makedirs(os.path.join(root, "step_000009"))
    from embrl.checkpoint import latest_checkpoint

    assert latest_checkpoint(root) == ck


@pytest.mark.slow
def test_hf_engine_on_the_tiny_vl_model_with_images(ray_cluster, shared_models, tmp_path):
    from embrl.config import load_config
    from tests.conftest import CONFIGS, ROOT

    cfg = load_config(os.path.join(CONFIGS, "dry_run.yaml"), [
        f"model.path={shared_models}/tiny-vl", f"data.dataset_dir={shared_models}/rft-vl", f"logging.output_dir={tmp_path}/vl",
        f"data.src={ROOT}/data/alfred/alfred_subset_train.jsonl", "rft.max_steps=2", "data.max_samples=32", "logging.progress_bar=false",
        f"reward.reward_file={ROOT}/tests/fixtures/length_reward.py"])
    d = RFTDriver(cfg)
    d.start()
    try:
        frozen_before = ray.get(d.learner.ranks[0].frozen_checksum.remote())
        names = ray.get(d.learner.ranks[0].frozen_names.remote())
        before = ray.get(d.learner.ranks[0].checksum.remote())
        d.run()
        assert ray.get(d.learner.ranks[0].frozen_checksum.remote()) == frozen_before  # no frozen parameter changed
        assert ray.get(d.learner.ranks[0].checksum.remote()) != before
        assert names and all("visual" in n for n in names) and any("merger" in n for n in names)  # tower and merger (freeze_prefix=visual)
        assert all(h["rollout/images_per_sample"] == 1.0 for h in d.history)
        learner_ck = ray.get(d.learner.ranks[0].checksum.remote())
        assert set(ray.get([e.weights_checksum.remote() for e in d.engines])) == {learner_ck}
    finally:
        d.shutdown()

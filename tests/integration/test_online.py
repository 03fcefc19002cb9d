"""Online multi-turn RFT on Ray (`pytest -k online`): environment workers play whole episode groups against the
mock engines; an env worker and an engine die mid-episode, and a resumed run carries on where the first stopped."""

import os
import threading
import time

import pytest
import ray

from actors.driver import RFTDriver
from embrl.config import load_config
from tests.conftest import CONFIGS, ROOT

pytestmark = [pytest.mark.ray, pytest.mark.slow]


def _cfg(tmp, shared, *extra):
    return load_config(os.path.join(CONFIGS, "rft_online_cpu.yaml"), [
        f"model.path={shared}/tiny-text", f"logging.output_dir={tmp}/run", f"data.src={ROOT}/data/alfred/alfred_subset_train.jsonl",
        "logging.tensorboard=false", "online.max_tasks=16", "online.max_invalid_actions=3", "rollout.mock.latency_base_s=0.1",
        "rft.max_steps=2", "rft.rollout_batch_size=1", "rft.train_batch_size=4", "rft.micro_train_batch_size=4",
        "checkpoint.save_steps=1", "rollout.generate_max_len=128",
        # one engine and one env worker: each actor is a process that imports torch, which dominates the test's time
        "rollout.num_engines=1", "online.num_env_workers=1", *extra])


def _when(cond, action, timeout=120):
    def loop():
        t0 = time.time()
        while not cond() and time.time() - t0 < timeout:
            time.sleep(0.02)
        time.sleep(0.05)  # the groups just sent are mid-episode: each turn takes the mock's 0.1 s
        action()
    t = threading.Thread(target=loop, daemon=True)
    t.start()
    return t


def _check_run(d, summary, steps):
    c, n = summary["counters"], d.cfg.rollout.n_samples_per_prompt
    # every group sent was played to the end exactly once (replays after a death are not counted again)
    assert c["prompts_sent"] == c["groups_generated"] + c.get("groups_dropped_overlong", 0) == c["groups_scored"]
    assert c["samples_generated"] == n * c["groups_generated"] == c["samples_scored"]
    leftover = ray.get(d.buffer.num_samples.remote()) // n
    assert c["groups_kept"] == c["groups_trained"] + leftover and c["samples_trained"] == steps * d.cfg.rft.train_batch_size
    keys = [(tuple(g["key"]), g["uid"]) for g in d.trained_groups]
    assert len(keys) == len(set(keys)), "a group was trained twice"
    for g in d.trained_groups:  # groups of one policy version (Group.policy_version raises otherwise), within the bound
        assert g["samples"] == n and g["step"] - 1 - d.cfg.rft.max_staleness <= g["version"] <= g["step"] - 1


def test_online_rft_survives_dying_workers_accounts_exactly_and_resumes(ray_cluster, shared_models, tmp_path, capsys):
    cfg = _cfg(tmp_path, shared_models)
    d = RFTDriver(cfg)
    d.start()
    killed = {}
    threads = [
        _when(lambda: d.counters["prompts_sent"] > 0, lambda: (killed.setdefault("env", d.online.workers[0]), ray.kill(d.online.workers[0]))),
        _when(lambda: d.step >= 1 and d.counters["prompts_sent"] > killed.get("sent", 1 << 30),
              lambda: (killed.setdefault("engine", d.engines[0]), ray.kill(d.engines[0]))),
    ]
    try:
        orig = d.train_step

        def step_and_mark():
            m = orig()
            killed.setdefault("sent", d.counters["prompts_sent"])  # the engine dies during the next step's episodes
            return m
        d.train_step = step_and_mark
        s = d.run()
        for t in threads:
            t.join(timeout=5)
        c = s["counters"]
        assert s["steps"] == 2 and "env" in killed and "engine" in killed
        assert c["env_workers_replaced"] == 1 and c["engines_replaced"] == 1 and c["groups_replayed"] >= 1
        assert d.online.workers[0] is not killed["env"] and d.engines[0] is not killed["engine"]
        _check_run(d, s, 2)
        last = d.history[-1]
        assert last["online/episodes"] > 0 and 0 < last["online/env_time_share"] < 1 and last["online/turns_per_episode"] >= 1
        first, first_ckpt = dict(c), s["checkpoint"]
    finally:
        d.shutdown()
    # resumed through the dry run's entry point (`embrl dry-run --config configs/rft_online_cpu.yaml`), in process
    import json

    from transformers import Qwen2ForCausalLM

    from actors.driver import run_dry_run

    with open(os.path.join(first_ckpt, "driver_state.json")) as f:
        pos = json.load(f)["feeder"]
    s = run_dry_run(_cfg(tmp_path, shared_models, "rft.max_steps=3", "checkpoint.resume=auto"))
    assert "dry run finished" in capsys.readouterr().out
    assert s["steps"] == 3 and [h["step"] for h in s["history"]] == [3] and s["history"][0]["online/episodes"] > 0
    c = s["counters"]
    assert c["prompts_sent"] > first["prompts_sent"] and c["samples_trained"] == 3 * 4 and c["groups_trained"] == first["groups_trained"] + 1
    assert c["env_workers_replaced"] == 1 and c["engines_replaced"] == 1  # the counters travel with the checkpoint
    with open(os.path.join(s["checkpoint"], "driver_state.json")) as f:
        assert json.load(f)["feeder"]["pos"] > pos["pos"]  # the feeder went on from where the first run stopped
    Qwen2ForCausalLM.from_pretrained(os.path.join(s["checkpoint"], "model"))


def test_online_paper_preset_runs_on_cpu_with_its_own_settings(ray_cluster, shared_models, tmp_path):
    """configs/rft_online_paper.yaml with test_presets.py's shrink (mock engines for vLLM, gloo under the broadcast
    path, a tiny Qwen2.5-VL) and one group of 8 episodes a step: DeepSpeed ZeRO-3 on 2 ranks with gradient
    accumulation, the broadcast weight sync, the online reward and the full-match filter as the preset sets them."""
    from tests.integration.test_presets import SIZES

    cfg = load_config(os.path.join(CONFIGS, "rft_online_paper.yaml"), [
        f"model.path={shared_models}/tiny-vl-preset", f"logging.output_dir={tmp_path}/run", f"data.src={ROOT}/data/alfred/alfred_subset_train.jsonl",
        *SIZES, "rft.train_batch_size=8", "rft.rollout_batch_size=1", "rft.max_steps=1", "online.num_env_workers=1", "online.max_tasks=8",
        "online.env_num_cpus=0.25", "rollout.generate_max_len=96", "rollout.num_engines=1",
        # a size: the first prompt is cut to fit (the preset's overlong=truncate) and episodes end at the limit
        "data.prompt_max_len=1536"])
    assert (cfg.reward.mode, cfg.online.protocol, cfg.online.max_env_steps, cfg.online.max_invalid_actions) == ("online", "embodiedbench", 30, 10)
    assert (cfg.learner.backend, cfg.learner.zero_stage, cfg.rollout.sync_backend, cfg.rollout.n_samples_per_prompt) == ("deepspeed", 3, "nccl", 8)
    assert (cfg.filter.metric, cfg.filter.lower, cfg.filter.upper, cfg.data.overlong) == ("full_match_fraction", 0.1, 0.9, "truncate")
    d = RFTDriver(cfg)
    d.start()
    try:
        s = d.run()
        assert s["steps"] == 1 and s["counters"]["samples_trained"] == 8 and len(d.trained_groups) == 1
        assert set(ray.get([e.weights_checksum.remote() for e in d.engines])) == {d.learner.collective("checksum", True)}
        h = d.history[0]
        assert 0 < h["online/success_rate"] < 1 and h["train/total_length"] > 1000  # a kept group has a spread
    finally:
        d.shutdown()

"""The miniature reproduction's pipeline, at a size that runs in a few minutes: base -> SFT -> SFT->SFT and
SFT->RFT, each evaluated interactively; the results table, per-episode records and the curves come out."""

import json
import os
import subprocess
import sys

import pytest

from tests.conftest import ROOT

pytestmark = [pytest.mark.ray, pytest.mark.slow, pytest.mark.long]


def test_repro_mini_fast_variant(tmp_path):
    """configs/repro_fast.yaml end to end; its RFT stage must raise the training reward above where it started, and
    every model is evaluated on EB-ALFRED and on the shipped EB-Habitat fixture's six sets."""
    out = tmp_path / "repro"
    env = dict(os.environ, RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0", DS_ACCELERATOR="cpu")
    p = subprocess.run([sys.executable, "-m", "launch.cli", "repro", "mini", "--config", "configs/repro_fast.yaml", f"repro.out_dir={out}"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads((out / "results.json").read_text())
    print("repro-fast stage seconds: " + ", ".join(f"{k} {v:.0f}" for k, v in res["timings_s"].items()) + f"; wall {res['wall_s']:.0f}")
    assert set(res["models"]) == {"base", "sft", "sft_sft", "sft_rft"}
    assert res["warmup_epochs"] == 40 and res["shared_sft"] is False and "(SFT per seed)" in (out / "results.md").read_text()
    # the short-context warm-up ran on the prompts' tails and SFT started from it
    warm = [json.loads(x) for x in (out / "seed0" / "sft_warmup" / "metrics.jsonl").read_text().splitlines()]
    full = [json.loads(x) for x in (out / "seed0" / "sft" / "metrics.jsonl").read_text().splitlines()]
    assert warm and full and max(r["sft/tokens"] for r in warm) > 0
    assert full[0]["sft/loss"] < warm[0]["sft/loss"]  # SFT starts from the warmed-up model, not from scratch
    for model, subsets in res["models"].items():
        recs = os.listdir(out / "seed0" / "eval" / model / "episodes" / "base")
        assert subsets["base"]["episodes"] == len(recs) == 2
    assert (out / "rft_curves.png").stat().st_size > 10_000 and "| sft_rft | base |" in (out / "results.md").read_text()
    # EB-Habitat, the out-of-domain half: every model on the six sets generated from the shipped fixture, 2 each
    from embrl.envs.habitat_tasks import EVAL_SUBSETS

    hab = res["habitat"]
    assert res["domains"]["eb_habitat"] == "EB-Habitat = out-of-domain (unseen)" and hab["episodes_per_subset"] == 2
    assert set(hab["models"]) == set(res["models"])
    for model, subsets in hab["models"].items():
        assert {s: subsets[s]["episodes"] for s in EVAL_SUBSETS} == {s: 2 for s in EVAL_SUBSETS} and subsets["all"]["episodes"] == 12
        assert 0 <= subsets["all"]["progress_rate"] <= 1
        recs = [json.loads(p.read_text()) for p in (out / "seed0" / "eval_habitat" / model / "episodes").glob("*/*.json")]
        assert len(recs) == 12 and all(r["planner_steps"] >= 1 for r in recs)
        assert sum(r["task_success"] for r in recs) / 12 == pytest.approx(subsets["all"]["success_rate"])
    md = (out / "results.md").read_text()
    assert "| | EB-ALFRED = in-domain (seen) |" in md and "EB-Habitat = out-of-domain (unseen) |" in md
    for model in res["models"]:  # its side-by-side row: EB-ALFRED's one subset (2), then EB-Habitat's pooled (12) and six sets (2)
        row = [x for x in md.splitlines() if x.startswith(f"| {model} | ") and "(12)" in x]
        assert len(row) == 1 and [c.rsplit(" ", 1)[-1] for c in row[0].strip("| ").split(" | ")[1:]] == ["(2)", "(12)"] + ["(2)"] * 6
    rft = [json.loads(x) for x in (out / "seed0" / "rft" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rft] == list(range(1, 21)) and all("train/accuracy_rewards_original" in r for r in rft)
    # GRPO with the real reward learns: the last 5 steps' mean reward is above the first 5 steps' (measured on 2 cores
    # for seeds 0, 1, 2: 0.09 -> 0.22, 0.15 -> 0.45, 0.12 -> 0.35); the 8 prompts recur every 2 steps, so both windows
    # see the same prompts
    first, last = (sum(r["train/reward"] for r in part) / 5 for part in (rft[:5], rft[-5:]))
    assert last > first + 0.05, [round(r["train/reward"], 3) for r in rft]
    assert sum(r["train/format_rewards"] for r in rft[-5:]) > sum(r["train/format_rewards"] for r in rft[:5])


# EmbodiedBench's prompt files are not shipped: these runs train and evaluate under embrl_v0, in the CPU prompt
V0 = ["eval.protocol=embrl_v0", "data.protocol=embrl_v0", "data.prompt_actions=scene"]


def test_repro_from_a_pretrained_sft_shares_it_across_seeds(tmp_path):
    """repro.sft_model: no base/SFT is trained; the shared models are evaluated once (greedy, same episodes), the
    per-seed stages twice, and SFT->SFT / SFT->RFT use the trajectories in repro.extra_src."""
    from embrl.models.tiny import build_tiny_model
    from launch.repro_config import load_repro_config

    cfg = load_repro_config(os.path.join(ROOT, "configs", "repro_mini.yaml"), ["model.tiny.hidden_size=64", "model.tiny.num_attention_heads=2",
                                                                         "model.tiny.num_key_value_heads=1", "model.tiny.intermediate_size=128",
                                                                         "model.tiny.num_hidden_layers=1"])
    base = build_tiny_model("qwen2", str(tmp_path / "base"), cfg.model.tiny, corpus_src=os.path.join(ROOT, cfg.data.src))
    out = tmp_path / "repro"
    env = dict(os.environ, RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0", DS_ACCELERATOR="cpu")
    p = subprocess.run([sys.executable, "-m", "launch.cli", "repro", "mini", f"repro.out_dir={out}", *V0, "repro.seeds=[0,1]", f"repro.base_model={base}",
                        f"repro.sft_model={base}", "repro.extra_src=data/alfred/alfred_subset_train.jsonl", "repro.extra_trajectories=3",
                        "sft.num_train_epochs=1", "sft.per_device_batch_size=2", "rft.max_steps=1", "rft.rollout_batch_size=2",
                        "rft.train_batch_size=8", "rollout.generate_max_len=16", "repro.eval_episodes_per_subset=1", "eval.max_new_tokens=16",
                        "filter.enabled=false"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads((out / "results.json").read_text())
    assert res["shared_sft"] is True and res["sft_model"] == base and res["extra_trajectories"] == 3
    assert not (out / "seed0" / "sft").exists() and not (out / "seed0" / "base").exists()
    assert [json.loads(x)["task_id"] for x in (out / "data" / "extra_trajectories.jsonl").read_text().splitlines()] == \
        [json.loads(x)["task_id"] for x in open(os.path.join(ROOT, "data/alfred/alfred_subset_train.jsonl")).read().splitlines()[:3]]
    for name in ("base", "sft"):
        assert res["per_seed"][name]["0"] == res["per_seed"][name]["1"] and not (out / "seed1" / "eval" / name).exists()
    for name in ("sft_sft", "sft_rft"):
        assert all((out / f"seed{s}" / "eval" / name / "summary.json").is_file() for s in (0, 1))
    assert all((out / f"seed{s}" / "rft" / "metrics.jsonl").is_file() for s in (0, 1))
    # rerun with repro.reuse after seed 1's RFT was lost: only that RFT and its evaluation run again
    import shutil

    shutil.rmtree(out / "seed1" / "rft")
    shutil.rmtree(out / "seed1" / "eval" / "sft_rft")
    kept = {p: p.stat().st_mtime for p in [*out.glob("seed*/eval/*/summary.json"), out / "seed0" / "rft" / "metrics.jsonl"]}
    p2 = subprocess.run(p.args + ["repro.reuse=true"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert p2.returncode == 0, p2.stderr[-3000:]
    assert all(path.stat().st_mtime == t for path, t in kept.items())  # those evaluations and seed 0's RFT were kept, not redone
    assert (out / "seed1" / "eval" / "sft_rft" / "summary.json").is_file() and (out / "seed1" / "rft" / "metrics.jsonl").is_file()
    again = json.loads((out / "results.json").read_text())
    assert again["per_seed"]["sft_sft"] == res["per_seed"]["sft_sft"] and again["per_seed"]["base"] == res["per_seed"]["base"]
    assert len([x for x in (out / "seed0" / "rft" / "metrics.jsonl").read_text().splitlines() if x.strip()]) == 1


def test_a_seed_whose_filter_starves_is_reported_and_the_others_go_on(tmp_path):
    """A random-weight "SFT" model earns no accuracy, so the accuracy filter keeps no group and RFT raises
    FilterStarvation: the repro records it for that seed, still evaluates base, SFT and SFT->SFT, writes the table
    and exits 0."""
    from embrl.models.tiny import build_tiny_model
    from launch.repro_config import load_repro_config

    cfg = load_repro_config(os.path.join(ROOT, "configs", "repro_mini.yaml"), ["model.tiny.hidden_size=64", "model.tiny.num_hidden_layers=1"])
    base = build_tiny_model("qwen2", str(tmp_path / "base"), cfg.model.tiny, corpus_src=os.path.join(ROOT, cfg.data.src))
    out = tmp_path / "repro"
    env = dict(os.environ, RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0", DS_ACCELERATOR="cpu")
    p = subprocess.run([sys.executable, "-m", "launch.cli", "repro", "mini", f"repro.out_dir={out}", *V0, "repro.seeds=[0]", f"repro.base_model={base}",
                        f"repro.sft_model={base}", "repro.extra_trajectories=2", "sft.num_train_epochs=1", "rft.max_steps=2",
                        "rft.max_generation_rounds=2", "rollout.generate_max_len=16", "repro.eval_episodes_per_subset=1", "eval.max_new_tokens=16"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads((out / "results.json").read_text())
    assert res["starved"]["0"]["step"] == 1 and "kept 0 of 8 prompt groups in 2 generation rounds" in res["starved"]["0"]["error"]
    assert set(res["models"]) == {"base", "sft", "sft_sft"} and not (out / "seed0" / "eval" / "sft_rft").exists()
    assert "SFT->RFT starved (FilterStarvation, no model; its row averages the other seeds) in seed 0 at step 1" in (out / "results.md").read_text()
    assert "seed 0: SFT->RFT starved at step 1" in p.stdout


def test_online_rft_beside_offline_at_the_same_generated_tokens(tmp_path):
    """configs/repro_mini_online.yaml (sizes shrunk): SFT->RFT online starts from the same SFT model as SFT->RFT and
    stops at the first step whose generation reaches the tokens the offline stage generated (here a random-weight
    "SFT" whose offline filter starves: the tokens it burned are the budget); both are evaluated into the table."""
    from embrl.models.tiny import build_tiny_model
    from launch.repro_config import load_repro_config

    cfg = load_repro_config(os.path.join(ROOT, "configs", "repro_mini_online.yaml"), ["model.tiny.hidden_size=64", "model.tiny.num_hidden_layers=1"])
    base = build_tiny_model("qwen2", str(tmp_path / "base"), cfg.model.tiny, corpus_src=os.path.join(ROOT, cfg.data.src))
    out = tmp_path / "repro"
    env = dict(os.environ, RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0", DS_ACCELERATOR="cpu")
    p = subprocess.run([sys.executable, "-m", "launch.cli", "repro", "mini", "--config", "configs/repro_mini_online.yaml", f"repro.out_dir={out}",
                        *V0, "repro.seeds=[0]", f"repro.base_model={base}", f"repro.sft_model={base}", "repro.extra_trajectories=2",
                        "repro.models=[sft,sft_rft,sft_rft_online]", "sft.num_train_epochs=1", "rft.max_steps=4", "rft.rollout_batch_size=2",
                        "rft.train_batch_size=8", "rft.max_generation_rounds=2", "rollout.generate_max_len=16", "online.max_invalid_actions=2",
                        "repro.eval_episodes_per_subset=1", "eval.max_new_tokens=16"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads((out / "results.json").read_text())
    budget = res["starved"]["0"]["generated_tokens"]
    assert budget > 0 and res["online"]["per_seed"]["0"]["token_budget"] == budget
    assert set(res["models"]) == {"sft", "sft_rft_online"}  # offline starved: no SFT->RFT row
    assert res["online"]["overrides"] == list(cfg.repro.online_overrides) and not res["online"]["starved"]
    steps = [json.loads(x) for x in (out / "seed0" / "rft_online" / "metrics.jsonl").read_text().splitlines()]
    spent = [r["rollout/generated_tokens"] for r in steps]
    # cumulative, stopped at the first step that reached the budget (or at rft.max_steps)
    assert spent == sorted(spent) and spent[-1] == res["online"]["per_seed"]["0"]["generated_tokens"]
    assert len(spent) < 4 and spent[-1] >= budget and all(x < budget for x in spent[:-1])
    assert all("online/success_rate_original" in r for r in steps) and all(r["filter/pass_rate"] == 1.0 for r in steps)  # filter.enabled=false
    assert (out / "seed0" / "eval" / "sft_rft_online" / "summary.json").is_file()
    md = (out / "results.md").read_text()
    assert "| sft_rft_online | base |" in md and "SFT->RFT online (reward.mode=online; overrides: reward.progress_weight=1.0" in md

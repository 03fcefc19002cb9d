"""The miniature reproduction's pipeline, at a size that runs in a few minutes: base -> SFT -> SFT->SFT and
SFT->RFT, each evaluated interactively; the results table, per-episode records and the curves come out."""

import json
import os
import subprocess
import sys

import pytest

from tests.conftest import ROOT

pytestmark = [pytest.mark.ray, pytest.mark.slow]


def test_repro_mini_fast_variant(tmp_path):
    out = tmp_path / "repro"
    env = dict(os.environ, RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0", DS_ACCELERATOR="cpu")
    p = subprocess.run([sys.executable, "-m", "launch.cli", "repro", "mini", f"repro.out_dir={out}", "repro.seeds=[0]", "repro.sft_trajectories=6",
                        "repro.extra_trajectories=6", "repro.rft_action_space=eb_alfred", "sft.num_train_epochs=2", "sft.per_device_batch_size=2",
                        "rft.max_steps=2", "rft.rollout_batch_size=2", "rft.train_batch_size=8", "rollout.generate_max_len=24",
                        "repro.eval_episodes_per_subset=2", "eval.max_new_tokens=24", "model.tiny.hidden_size=64", "model.tiny.num_attention_heads=2",
                        "model.tiny.num_key_value_heads=1", "model.tiny.intermediate_size=128", "model.tiny.num_hidden_layers=1", "filter.enabled=false",
                        "repro.warmup_epochs=1", "sft.group_by_prompt=true"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads((out / "results.json").read_text())
    assert set(res["models"]) == {"base", "sft", "sft_sft", "sft_rft"}
    assert res["warmup_epochs"] == 1 and res["shared_sft"] is False and "(SFT per seed)" in (out / "results.md").read_text()
    # the short-context warm-up ran on the prompts' tails and SFT started from it
    warm = [json.loads(x) for x in (out / "seed0" / "sft_warmup" / "metrics.jsonl").read_text().splitlines()]
    full = [json.loads(x) for x in (out / "seed0" / "sft" / "metrics.jsonl").read_text().splitlines()]
    assert warm and full and max(r["sft/tokens"] for r in warm) > 0
    assert full[0]["sft/loss"] < warm[0]["sft/loss"]  # SFT starts from the warmed-up model, not from scratch
    for model, subsets in res["models"].items():
        recs = os.listdir(out / "seed0" / "eval" / model / "episodes" / "base")
        assert subsets["base"]["episodes"] == len(recs) == 2
    assert (out / "rft_curves.png").stat().st_size > 10_000 and "| sft_rft | base |" in (out / "results.md").read_text()
    rft = [json.loads(x) for x in (out / "seed0" / "rft" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rft] == [1, 2] and all("train/accuracy_rewards_original" in r for r in rft)

"""bench/diagnostics/score_policies.py: every policy is scored on the same prompts with the same request seeds."""

import pytest

from bench.diagnostics.score_policies import requests_for, score_policy
from embrl.config import load_config
from embrl.data.rft_dataset import build_rft_dataset, load_rft_dataset
from embrl.models.tiny import build_tiny_model
from tests.conftest import SUBSET_TRAIN


@pytest.fixture(scope="module")
def model_and_rows(tmp_path_factory):
    d = tmp_path_factory.mktemp("score")
    cfg = load_config(None, ["data.action_space=eb_alfred", "data.prompt_template=eb_alfred", "data.render_observations=false",
                             "data.max_samples=2", "rollout.generate_max_len=8"])
    model = build_tiny_model("qwen2", str(d / "m"), cfg.model.tiny, SUBSET_TRAIN)
    build_rft_dataset(SUBSET_TRAIN, str(d / "ds"), cfg, progress=False)
    return model, load_rft_dataset(str(d / "ds")).to_list(), cfg


def test_requests_are_seeded_by_prompt_alone(model_and_rows):
    _, rows, _ = model_and_rows
    seeds = [r.seed for r in requests_for(rows, 3, seed=0)]
    assert seeds == [r.seed for r in requests_for(rows, 3, seed=0)] and len(set(seeds)) == len(rows)
    assert seeds != [r.seed for r in requests_for(rows, 3, seed=1)]
    assert [r.seed for r in requests_for(rows[1:], 3, seed=0)] == seeds[1:]  # a prompt's seed does not depend on the others
    assert all(r.n == 3 and r.label == row["label"] for r, row in zip(requests_for(rows, 3, 0), rows))


def test_every_sample_is_scored(model_and_rows):
    model, rows, cfg = model_and_rows
    a = score_policy(model, rows, cfg, samples=3, seed=0)
    assert a["samples"] == len(rows) * 3 == 6
    assert 0.0 <= a["parsed"] <= 1.0 and a["reward"] == pytest.approx(a["format"] + a["accuracy"])

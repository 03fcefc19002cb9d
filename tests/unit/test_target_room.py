"""Room to answer (embrl/data/target_room.py): a generation limit that cuts more than repro.max_cut_answers of the
expert's answers in the model's tokenizer stops the repro before anything trains, naming the key."""

import os
import subprocess
import sys

import pytest

from embrl.config import ConfigError, load_config
from embrl.data.target_room import assistant_lengths, check_room, length_summary
from tests.conftest import CONFIGS, ROOT, SUBSET_TRAIN


def test_a_limit_that_cuts_more_than_the_share_is_refused_one_that_cuts_less_warns():
    lengths = [10] * 8 + [50, 60]
    assert length_summary(lengths) == {"rows": 10, "median": 10, "p90": 60, "max": 60}
    with pytest.raises(ConfigError, match=r"'rollout.generate_max_len'=40 cuts 2 of 10 expert answers in rows \(tokens: median 10, "
                                          r"p90 60, max 60\).*raise 'rollout.generate_max_len' to at least 60"):
        check_room(lengths, {"rollout.generate_max_len": 40}, "rows", 0.1)
    assert check_room(lengths, {"eval.max_new_tokens": 55}, "rows", 0.1) == [
        "warning: 'eval.max_new_tokens'=55 cuts 1 of 10 expert answers in rows (tokens: median 10, p90 60, max 60)"]
    assert check_room(lengths, {"eval.max_new_tokens": 60, "rollout.generate_max_len": 100}, "rows", 0.1) == []
    assert check_room(lengths, {"rollout.generate_max_len": 40}, "rows", 0.2) != []  # 2 of 10 is not above 20%


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from embrl.models.tiny import build_tiny_model

    d = str(tmp_path_factory.mktemp("m"))
    build_tiny_model("qwen2", d, load_config(None).model.tiny, SUBSET_TRAIN)
    return d


def test_lengths_are_the_last_assistant_turn_in_the_tokenizer(tiny):
    from transformers import AutoTokenizer

    tok = AutoTokenizer.from_pretrained(tiny)
    plan = '{"executable_plan": [{"action_id": 40, "action_name": "find a GarbageCan"}]}'
    rows = [{"messages": [{"role": "user", "content": "long prompt " * 50}, {"role": "assistant", "content": "x"},
                          {"role": "user", "content": "again"}, {"role": "assistant", "content": plan}]},
            {"messages": [{"role": "user", "content": "p"}, {"role": "assistant", "content": [{"type": "text", "text": plan}]}]}]
    n = len(tok(plan, add_special_tokens=False)["input_ids"])
    assert n > 5 and assistant_lengths(rows, tok) == [n, n]


def test_the_repro_stops_before_training_when_the_limits_cut_the_expert_plans(tiny, tmp_path):
    """A pretrained base (its tokenizer known up front) and 8 new tokens: exit 2, nothing trained (the shipped
    SmolLM2 preset's own limits: tests/e2e/test_smollm2.py::test_repro_smol_limits_hold_the_expert_answers_in_smollm2s_tokenizer)."""
    out = tmp_path / "repro"
    args = ["--config", os.path.join(CONFIGS, "repro_smol.yaml"), f"model.path={tiny}", f"repro.out_dir={out}",
            f"data.src={SUBSET_TRAIN}", "repro.sft_trajectories=4", "repro.extra_trajectories=2", "eval.max_new_tokens=8"]
    p = subprocess.run([sys.executable, "-m", "launch.cli", "repro", "mini", *args], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 2, p.stderr[-2000:]
    assert "'eval.max_new_tokens'=8 cuts" in p.stderr and "repro.max_cut_answers" in p.stderr
    assert not (out / "seed0").exists()  # nothing trained
    assert (out / "data" / "sft_rows" / "sft.jsonl").exists()

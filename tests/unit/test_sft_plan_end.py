"""bench/diagnostics/sft_plan_end.py: where a planner ends its plan, teacher-forced on the expert answer."""

import json

import torch

from embrl.config import load_config
from tests.conftest import SUBSET_TRAIN

PLAN = ["find a Towel", "pick up the Towel", "find a Bathtub", "put down the object in hand"]


class Teacher:
    """Predicts each next token of the sequence it is given, except tokens holding `miss` (the plan's closing `]`),
    where it predicts token 0: a planner that goes on where the expert ends."""

    def __init__(self, tok, miss=None):
        self.tok, self.miss = tok, miss

    def __call__(self, input_ids, logits_to_keep):
        ids = input_ids[0].tolist()
        T, V = len(ids), len(self.tok)
        logits = torch.zeros(1, logits_to_keep, V)
        for i in range(logits_to_keep - 1):
            nxt = ids[T - logits_to_keep + 1 + i]
            wrong = self.miss is not None and self.miss in self.tok.decode([nxt])
            logits[0, i, 0 if wrong else nxt] = 10.0
        return type("Out", (), {"logits": logits})()


def test_plan_ends_where_the_expert_ends_or_goes_on(tmp_path):
    from transformers import AutoTokenizer

    from bench.diagnostics.sft_plan_end import plan_ends
    from embrl.models.tiny import build_tiny_model

    d = str(tmp_path / "m")
    build_tiny_model("qwen2", d, load_config(None).model.tiny, SUBSET_TRAIN)
    tok = AutoTokenizer.from_pretrained(d)
    answer = json.dumps({"reasoning_and_reflection": "Carry it.", "executable_plan": [{"action_name": a, "action_id": 1} for a in PLAN]})
    rows = [{"messages": [{"role": "user", "content": "Carry a towel to the bath tub."}, {"role": "assistant", "content": answer}]}] * 2
    right = plan_ends(Teacher(tok), tok, rows, 2)
    assert right["plans"] == 2 and right["greedy_ends_at_the_last_step"] == 2 and right["mean_p_end_at_the_last_step"] > 0.9
    assert right["inner_steps"] == 6 and right["greedy_goes_on_after_inner_steps"] == 6
    looper = plan_ends(Teacher(tok, miss="]"), tok, rows, 2)
    assert looper["greedy_ends_at_the_last_step"] == 0 and looper["mean_p_end_at_the_last_step"] < 0.01
    assert looper["greedy_goes_on_after_inner_steps"] == 6
    assert plan_ends(Teacher(tok), tok, [{"messages": [rows[0]["messages"][0], {"role": "assistant", "content": "no plan"}]}], 1)["plans"] == 0

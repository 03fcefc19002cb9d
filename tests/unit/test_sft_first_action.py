"""bench/diagnostics/sft_first_action.py: the first action a planner writes, by kind of row, against the expert plan."""

import json

import torch

from embrl.config import load_config
from tests.conftest import SUBSET_TRAIN

PLAN = ["find a Towel", "pick up the Towel", "find a Bathtub", "put down the object in hand"]
OK = "Last action executed successfully."


def _row(history, answer):
    lines = "".join(f"Step {i}, action id {i}, {a}, env feedback: {fb}\n" for i, (a, fb) in enumerate(history))
    prompt = "## Now the human instruction is: Carry a towel to the bath tub.\n" + (f"## The action history:\n{lines}" if history else "")
    target = json.dumps({"executable_plan": [{"action_name": a, "action_id": 1} for a in answer]})
    return {"messages": [{"role": "user", "content": prompt}, {"role": "assistant", "content": target}]}


class Scripted:
    """Writes the given names, one per row in order, wherever it is asked for the first action."""

    def __init__(self, tok, names):
        self.tok, self.names = tok, list(names)

    def generate(self, input_ids, max_new_tokens, do_sample):
        assert not do_sample and max_new_tokens >= 8
        said = self.tok(self.names.pop(0) + '", "action_id": 1}', add_special_tokens=False)["input_ids"]
        return torch.cat([input_ids, torch.tensor([said])], 1)


def test_first_actions_by_row_kind(tmp_path):
    from transformers import AutoTokenizer

    from bench.diagnostics.sft_first_action import first_actions, row_kind
    from embrl.models.tiny import build_tiny_model

    d = str(tmp_path / "m")
    build_tiny_model("qwen2", d, load_config(None).model.tiny, SUBSET_TRAIN)
    tok = AutoTokenizer.from_pretrained(d)
    rows = [_row([], PLAN), _row([], PLAN),  # first plans
            _row([(PLAN[0], OK), (PLAN[1], OK)], PLAN[2:]), _row([(PLAN[0], OK), (PLAN[1], OK)], PLAN[2:]),  # step rows
            _row([(PLAN[0], OK), ("put down the object in hand", "Last action is invalid. The robot is not holding any object.")], PLAN[1:])]
    assert [row_kind(r["messages"][0]["content"]) for r in rows] == ["first_plan"] * 2 + ["step"] * 2 + ["replan"]
    said = ["find a Bathtub", "find a Towel", "find a Towel", "find a Bathtub", "open the Fridge"]
    got = first_actions(Scripted(tok, said), tok, rows, 5)
    assert got == {"first_plan": {"rows": 2, "a_later_step": 1, "right": 1},
                   "step": {"rows": 2, "an_earlier_step": 1, "right": 1},
                   "replan": {"rows": 1, "other": 1}}
    assert first_actions(Scripted(tok, said), tok, rows, 1) == {"first_plan": {"rows": 1, "a_later_step": 1}}

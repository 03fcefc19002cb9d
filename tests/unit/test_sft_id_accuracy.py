"""bench/diagnostics/sft_id_accuracy.py: teacher-forced accuracy split into action-id tokens and the rest, whole ids counted."""

import json
from types import SimpleNamespace

import torch

from embrl.config import load_config
from tests.conftest import SUBSET_TRAIN

PLAN = {"executable_plan": [{"action_id": 40, "action_name": "find a GarbageCan"}, {"action_id": 133, "action_name": "put down the object in hand"}]}
ROWS = [{"messages": [{"role": "user", "content": "Put the apple in the bin."}, {"role": "assistant", "content": json.dumps(PLAN)}]}] * 3


class Oracle:
    """Predicts each next token of its input, except that tokens in `miss` come out as token 0."""

    def __init__(self, vocab, miss=()):
        self.vocab, self.miss = vocab, set(miss)

    def __call__(self, input_ids, logits_to_keep):
        nxt = input_ids[0, 1:].tolist() + [0]
        out = torch.zeros(1, len(nxt), self.vocab)
        for i, t in enumerate(nxt):
            out[0, i, 0 if t in self.miss else t] = 1.0
        return SimpleNamespace(logits=out[:, -logits_to_keep:])


def test_shares_split_by_id_tokens_and_whole_ids_counted(tmp_path):
    from transformers import AutoTokenizer

    from bench.diagnostics.sft_id_accuracy import accuracy
    from embrl.models.tiny import build_tiny_model

    d = str(tmp_path / "m")
    build_tiny_model("qwen2", d, load_config(None).model.tiny, SUBSET_TRAIN)
    tok = AutoTokenizer.from_pretrained(d)
    V = len(tok)
    assert accuracy(Oracle(V), tok, ROWS, 2) == {"rows": 2, "id_token_accuracy": 1.0, "other_token_accuracy": 1.0, "whole_ids_right": 4,
                                                  "whole_names_right": 4, "whole_steps_right": 4, "ids": 4}
    digits = {t for t in range(V) if tok.decode([t]).strip().isdigit()}
    wrong_ids = accuracy(Oracle(V, digits), tok, ROWS, 2)
    assert wrong_ids["id_token_accuracy"] == 0.0 and wrong_ids["whole_ids_right"] == 0 and wrong_ids["other_token_accuracy"] == 1.0
    assert wrong_ids["whole_names_right"] == 4 and wrong_ids["whole_steps_right"] == 0


def test_names_and_steps_counted_whichever_key_leads(tmp_path):
    """A missed name token costs that step, not the id; name-first rows (data.sft_plan_order) pair up the same way."""
    from transformers import AutoTokenizer

    from bench.diagnostics.sft_id_accuracy import accuracy
    from embrl.models.tiny import build_tiny_model

    d = str(tmp_path / "m")
    build_tiny_model("qwen2", d, load_config(None).model.tiny, SUBSET_TRAIN)
    tok = AutoTokenizer.from_pretrained(d)
    name_first = {"executable_plan": [{"action_name": s["action_name"], "action_id": s["action_id"]} for s in PLAN["executable_plan"]]}
    for plan in (PLAN, name_first):
        text = json.dumps(plan)
        rows = [{"messages": [ROWS[0]["messages"][0], {"role": "assistant", "content": text}]}] * 2
        rest = set(tok(text.replace("GarbageCan", ""), add_special_tokens=False)["input_ids"])
        miss = set(tok(text, add_special_tokens=False)["input_ids"]) - rest  # tokens only "GarbageCan" uses
        assert miss
        got = accuracy(Oracle(len(tok), miss), tok, rows, 2)
        assert (got["whole_ids_right"], got["whole_names_right"], got["whole_steps_right"], got["ids"]) == (4, 2, 2, 4)

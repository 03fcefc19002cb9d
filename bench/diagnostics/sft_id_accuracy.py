"""Where an SFT planner's answers go wrong: teacher-forced next-token accuracy on the expert's answer, split into the
tokens of the action ids and the rest, and how many whole ids, whole names and whole steps (id and name) are right
(every token of them). A cheap check (one forward per row, no generation) of whether a model learned the action
list's name -> id lookup; with `data.sft_plan_order=name_first` rows the name comes first and the id is the lookup.

    python -m bench.diagnostics.sft_id_accuracy --model DIR --rows runs/repro_smol/data/sft_rows [--n 20]
"""

from __future__ import annotations

import argparse
import json
import re

ID = re.compile(r'"action_id": (\d+)')
NAME = re.compile(r'"action_name": "([^"]*)"')


def prompt_ids(tok, msgs) -> list:
    """The row's prompt as the planner sees it: its chat template up to the assistant turn."""
    return tok(tok.apply_chat_template(msgs[:-1], add_generation_prompt=True, tokenize=False), add_special_tokens=False)["input_ids"]


def teacher_forced(model, tok, msgs):
    """The expert answer's tokens, their character offsets, and the logits that predict each of them."""
    import torch

    enc = tok(msgs[-1]["content"], add_special_tokens=False, return_offsets_mapping=True)
    toks = enc["input_ids"]
    with torch.no_grad():
        logits = model(input_ids=torch.tensor([prompt_ids(tok, msgs) + toks]), logits_to_keep=len(toks) + 1).logits[0, :-1]
    return toks, enc["offset_mapping"], logits


def accuracy(model, tok, rows, n: int) -> dict:
    right = {"id": 0, "other": 0}
    count = {"id": 0, "other": 0}
    whole, ids, names, steps = 0, 0, 0, 0
    for row in rows[:n]:
        answer = row["messages"][-1]["content"]
        toks, offsets, logits = teacher_forced(model, tok, row["messages"])
        pred = logits.argmax(-1).tolist()
        spans = [m.span(1) for m in ID.finditer(answer)]
        name_spans = [m.span(1) for m in NAME.finditer(answer)]
        for j, (a, b) in enumerate(offsets):
            kind = "id" if any(a < e and b > s for s, e in spans) else "other"
            right[kind] += pred[j] == toks[j]
            count[kind] += 1

        def all_right(s, e):
            return all(pred[j] == toks[j] for j, (a, b) in enumerate(offsets) if a < e and b > s)

        id_ok = [all_right(s, e) for s, e in spans]
        name_ok = [all_right(s, e) for s, e in name_spans]
        ids += len(spans)
        whole += sum(id_ok)
        names += sum(name_ok)
        steps += sum(i and m for i, m in zip(id_ok, name_ok))  # the plan's steps pair up in order, whichever key leads
    return {"rows": min(n, len(rows)), "id_token_accuracy": round(right["id"] / max(count["id"], 1), 3),
            "other_token_accuracy": round(right["other"] / max(count["other"], 1), 3), "whole_ids_right": whole,
            "whole_names_right": names, "whole_steps_right": steps, "ids": ids}


def compare_models(measure, default_n: int) -> None:
    """The CLI of the SFT benches: `--model` (repeatable) and `--rows`; prints {"model", **measure(model, tok, rows, n)}
    per model, each loaded in fp32, on the same rows."""
    import torch
    from transformers import AutoModelForCausalLM, AutoTokenizer

    from embrl.data.sft_rows import read_sharegpt

    ap = argparse.ArgumentParser()
    ap.add_argument("--model", required=True, action="append", help="repeat to compare models on the same rows")
    ap.add_argument("--rows", required=True, help="sharegpt rows (a directory holding sft.jsonl, or the file)")
    ap.add_argument("--n", type=int, default=default_n)
    a = ap.parse_args()
    rows = read_sharegpt(a.rows)[0]
    for m in a.model:
        tok = AutoTokenizer.from_pretrained(m)
        model = AutoModelForCausalLM.from_pretrained(m, dtype=torch.float32).eval()
        print(json.dumps({"model": m, **measure(model, tok, rows, a.n)}), flush=True)


def main() -> None:
    compare_models(accuracy, 20)


if __name__ == "__main__":
    main()

"""What an SFT planner writes as the first action of its plan, by kind of row: a first plan (no history), a replan
(the history ends in a failed action) or a step row (the expert's first actions, all executed). Greedy, after the
expert answer's text up to the first action name, so only the choice of that first action is measured: right, one of
the expert plan's later actions (the plan started in the middle), or something else. A planner that writes
`find a Bathtub, put down` as the first plan of "carry a towel to the bath tub" has learned the step rows' answers
without reading the history.

    python -m bench.sft_first_action --model DIR --rows runs/repro_smol/data/extra_rows [--n 63]
"""

from __future__ import annotations

import argparse
import json
import re
from collections import Counter
from typing import Dict, List

NAME = re.compile(r'"action_name": "([^"]*)"')
HISTORY = "## The action history"
STEP = re.compile(r"^Step \d+, action id \d+, (.*?), env feedback: (.*)$", re.M)


def row_kind(prompt: str) -> str:
    if HISTORY not in prompt:
        return "first_plan"
    steps = STEP.findall(prompt.split(HISTORY, 1)[1])
    return "replan" if steps and "invalid" in steps[-1][1] else "step"


def expert_plan(prompt: str, answer: str) -> List[str]:
    """The whole expert plan a row comes from: its executed history, then its answer."""
    done = [a for a, fb in STEP.findall(prompt.split(HISTORY, 1)[1]) if "invalid" not in fb] if HISTORY in prompt else []
    return done + NAME.findall(answer)


def first_actions(model, tok, rows, n: int) -> Dict[str, Dict[str, int]]:
    import torch

    out: Dict[str, Counter] = {}
    for row in rows[:n]:
        msgs = row["messages"]
        prompt_text, answer = msgs[0]["content"], msgs[-1]["content"]
        m = NAME.search(answer)
        if m is None or not isinstance(prompt_text, str):
            continue
        kind = row_kind(prompt_text)
        prompt = tok(tok.apply_chat_template(msgs[:-1], add_generation_prompt=True, tokenize=False), add_special_tokens=False)["input_ids"]
        lead = tok(answer[: m.start(1)], add_special_tokens=False)["input_ids"]
        with torch.no_grad():
            gen = model.generate(torch.tensor([prompt + lead]), max_new_tokens=12, do_sample=False)[0, len(prompt) + len(lead):]
        said = tok.decode(gen, skip_special_tokens=True).split('"', 1)[0]
        plan = expert_plan(prompt_text, answer)
        done = len(plan) - len(NAME.findall(answer))  # where this row's answer starts in the plan
        c = out.setdefault(kind, Counter())
        c["rows"] += 1
        if said == m.group(1):
            c["right"] += 1
        elif said in plan[done + 1:]:
            c["a_later_step"] += 1
        elif said in plan[:done]:
            c["an_earlier_step"] += 1
        else:
            c["other"] += 1
    return {k: dict(v) for k, v in sorted(out.items())}


def main() -> None:
    import torch
    from transformers import AutoModelForCausalLM, AutoTokenizer

    from embrl.data.sft_rows import read_sharegpt

    ap = argparse.ArgumentParser()
    ap.add_argument("--model", required=True, action="append", help="repeat to compare models on the same rows")
    ap.add_argument("--rows", required=True, help="sharegpt rows (a directory holding sft.jsonl, or the file)")
    ap.add_argument("--n", type=int, default=63)
    a = ap.parse_args()
    rows = read_sharegpt(a.rows)[0]
    for m in a.model:
        tok = AutoTokenizer.from_pretrained(m)
        model = AutoModelForCausalLM.from_pretrained(m, dtype=torch.float32).eval()
        print(json.dumps({"model": m, **first_actions(model, tok, rows, a.n)}), flush=True)


if __name__ == "__main__":
    main()

"""What an SFT planner writes as the first action of its plan, by kind of row: a first plan (no history), a replan
(the history ends in a failed action) or a step row (the expert's first actions, all executed). Greedy, after the
expert answer's text up to the first action name, so only the choice of that first action is measured: right, one of
the expert plan's later actions (the plan started in the middle), or something else. A planner that writes
`find a Bathtub, put down` as the first plan of "carry a towel to the bath tub" has learned the step rows' answers
without reading the history.

    python -m bench.diagnostics.sft_first_action --model DIR --rows runs/repro_smol/data/extra_rows [--n 63]
"""

from __future__ import annotations

import re
from collections import Counter
from typing import Dict, List, Tuple

from bench.diagnostics.sft_id_accuracy import NAME, compare_models, prompt_ids

HISTORY = "## The action history"
STEP = re.compile(r"^Step \d+, action id \d+, (.*?), env feedback: (.*)$", re.M)


def history(prompt: str) -> List[Tuple[str, str]]:
    """(action, feedback) of each step the prompt's history shows; [] for a first plan."""
    return STEP.findall(prompt.split(HISTORY, 1)[1]) if HISTORY in prompt else []


def row_kind(prompt: str) -> str:
    if HISTORY not in prompt:
        return "first_plan"
    steps = history(prompt)
    return "replan" if steps and "invalid" in steps[-1][1] else "step"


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
        prompt = prompt_ids(tok, msgs)
        lead = tok(answer[: m.start(1)], add_special_tokens=False)["input_ids"]
        with torch.no_grad():
            gen = model.generate(torch.tensor([prompt + lead]), max_new_tokens=12, do_sample=False)[0, len(prompt) + len(lead):]
        said = tok.decode(gen, skip_special_tokens=True).split('"', 1)[0]
        executed = [a for a, fb in history(prompt_text) if "invalid" not in fb]
        plan, done = executed + NAME.findall(answer), len(executed)  # the whole expert plan; where this answer starts in it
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
    compare_models(first_actions, 63)


if __name__ == "__main__":
    main()

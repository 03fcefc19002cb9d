"""Whether an SFT planner ends its plan where the expert's ends: teacher-forced on the expert answer, the model's
prediction at the token that closes each step (`}` and what follows it: `}, {` goes on, `}]` ends). Reports, for the
last step, how often the greedy token ends the plan and the mean probability of the expert's closing token; for the
other steps, how often the greedy token goes on. A planner that loops (`find, pick up, find, put down`, again, until
the token limit) goes on at the last step.

    python -m bench.diagnostics.sft_plan_end --model DIR --rows runs/repro_smol/data/extra_rows [--n 63]
"""

from __future__ import annotations

import re

from bench.diagnostics.sft_id_accuracy import compare_models, teacher_forced

STEP_CLOSE = re.compile(r"\}\s*[,\]]")  # a step object's `}` and the separator after it


def plan_ends(model, tok, rows, n: int) -> dict:
    ends = goes_on = last = inner = 0
    p_end = 0.0
    for row in rows[:n]:
        answer = row["messages"][-1]["content"]
        plan_at = answer.find('"executable_plan"')
        seps = [m.end() - 1 for m in STEP_CLOSE.finditer(answer, plan_at)] if plan_at >= 0 else []
        if not seps:
            continue
        toks, offsets, logits = teacher_forced(model, tok, row["messages"])
        probs = logits.float().softmax(-1)
        for sep in seps:
            # the token holding the separator after `}`: where going on and ending part
            j = next(k for k, (a, b) in enumerate(offsets) if a <= sep < b)
            right = int(probs[j].argmax()) == toks[j]
            if answer[sep] == "]":
                last += 1
                ends += right
                p_end += float(probs[j, toks[j]])
            else:
                inner += 1
                goes_on += right
    return {"plans": last, "greedy_ends_at_the_last_step": ends, "mean_p_end_at_the_last_step": round(p_end / max(last, 1), 3),
            "inner_steps": inner, "greedy_goes_on_after_inner_steps": goes_on}


def main() -> None:
    compare_models(plan_ends, 63)


if __name__ == "__main__":
    main()

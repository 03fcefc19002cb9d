"""Greedy answers of SFT models on a repro's RFT prompts, scored with the RFT reward: does the model continue the
plan from the prompt's history (the per-step prompts show the expert's first k actions, all succeeded), or restart it?

    python docs/results/repro_smol_name_first_20261220/greedy_rft_prompts.py runs/repro_smol/data/rft_eb_alfred MODEL [MODEL ...]
"""

import json
import sys

import torch
from transformers import AutoModelForCausalLM, AutoTokenizer

from embrl.actions import eb_alfred
from embrl.data.rft_dataset import load_rft_dataset
from embrl.models.processor import text_only_messages
from embrl.plan import parse_response, plan_items
from embrl.reward import RewardRules, score_response


def main() -> None:
    data, models = sys.argv[1], sys.argv[2:]
    prompts = load_rft_dataset(data).to_list()
    amap = eb_alfred().as_map()
    for m in models:
        tok = AutoTokenizer.from_pretrained(m)
        model = AutoModelForCausalLM.from_pretrained(m, dtype=torch.float32).eval()
        acc, restarts, rows = [], 0, []
        for r in prompts:
            msgs = text_only_messages(json.loads(r["message"]))
            enc = tok.apply_chat_template(msgs, add_generation_prompt=True, return_tensors="pt", return_dict=True)
            out = model.generate(**enc, max_new_tokens=384, do_sample=False)
            text = tok.decode(out[0, enc["input_ids"].shape[1]:], skip_special_tokens=True)
            s = score_response(text, list(r["label"]), amap, RewardRules())
            plan = [str(it.get("action_name", "")) for it in plan_items(parse_response(text).obj) or [] if isinstance(it, dict)]
            history = list(r["history"])
            restart = bool(history) and bool(plan) and plan[0] == history[0]  # begins again with an executed action
            restarts += restart
            acc.append(s.accuracy_reward)
            rows.append({"step": int(r["step"]), "history": len(history), "label": list(r["label"])[:2], "plan": plan[:3],
                         "accuracy": round(s.accuracy_reward, 3), "format": round(s.format_reward, 3), "restarts": restart})
            print(json.dumps(rows[-1]), flush=True)
        with_h = [a for a, r in zip(acc, rows) if r["history"]]
        print(json.dumps({"model": m, "prompts": len(acc), "mean_accuracy": round(sum(acc) / len(acc), 3),
                          "prompts_with_accuracy": sum(a > 0 for a in acc), "with_history": len(with_h),
                          "with_history_accuracy": round(sum(with_h) / max(len(with_h), 1), 3),
                          "parsed": sum(bool(r["plan"]) for r in rows),
                          "parsed_with_history": sum(bool(r["plan"]) for r in rows if r["history"]),
                          "restarts_the_executed_plan": restarts}), flush=True)


if __name__ == "__main__":
    main()

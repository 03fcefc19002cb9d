"""Score policies on the same RFT prompts with the RFT reward: a fixed number of samples per prompt, one seed for
every policy. The training logs' means cannot compare runs whose prompt streams differ (filter.skip_rounds rests
some prompts); this puts every policy on the same prompts.

    python bench/score_policies.py --dataset runs/data/rft_waste --prompts 48 MODEL [MODEL ...]
"""

from __future__ import annotations

import argparse
import json

import torch


def score_policy(model_path: str, rows, action_map, samples: int, max_new_tokens: int, temperature: float, seed: int,
                 curve: str = "progressive") -> dict:
    from transformers import AutoModelForCausalLM, AutoTokenizer

    from embrl.reward import RewardRules, score_response

    rules = RewardRules(accuracy_curve=curve)

    torch.manual_seed(seed)
    tok = AutoTokenizer.from_pretrained(model_path)
    model = AutoModelForCausalLM.from_pretrained(model_path).eval()
    fmt = acc = 0.0
    parsed = n = 0
    for row in rows:
        text = tok.apply_chat_template(json.loads(row["message"]), tokenize=False, add_generation_prompt=True)
        ids = tok(text, return_tensors="pt").input_ids
        with torch.no_grad():
            out = model.generate(ids.repeat(samples, 1), max_new_tokens=max_new_tokens, do_sample=True, temperature=temperature,
                                 top_p=1.0, top_k=0, pad_token_id=tok.pad_token_id)
        for o in out:
            s = score_response(tok.decode(o[ids.shape[1]:], skip_special_tokens=True), row["label"], action_map, rules)
            fmt, acc, n = fmt + s.format_reward, acc + s.accuracy_reward, n + 1
            parsed += s.reason != "parse_error"
    return {"model": model_path, "samples": n, "format": fmt / n, "accuracy": acc / n, "reward": (fmt + acc) / n, "parsed": parsed / n}


def main() -> None:
    from embrl.actions import get_action_space
    from embrl.data.rft_dataset import load_rft_dataset

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("models", nargs="+")
    ap.add_argument("--dataset", required=True, help="an RFT dataset directory (a run's data.dataset_dir)")
    ap.add_argument("--prompts", type=int, default=48, help="the first N prompts (data.max_samples of the run)")
    ap.add_argument("--samples", type=int, default=4)
    ap.add_argument("--max-new-tokens", type=int, default=160)
    ap.add_argument("--temperature", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--accuracy-curve", default="progressive", choices=("progressive", "linear"))
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    rows = load_rft_dataset(a.dataset).to_list()[: a.prompts]
    action_map = get_action_space(rows[0]["action_space"]).as_map()
    for m in a.models:
        print(json.dumps(score_policy(m, rows, action_map, a.samples, a.max_new_tokens, a.temperature, a.seed)), flush=True)


if __name__ == "__main__":
    main()

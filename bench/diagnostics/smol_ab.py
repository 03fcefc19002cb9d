"""Interleaved A/B timing of the learner levers on one RFT group (1 prompt x 4 samples): old log-probs + one
train_round per setting, the settings taken in turn `--rounds` times, so a machine whose load changes by the minute
(other jobs on 2 cores) weighs every setting alike; the hf engine's generate for the full and the scene prompt too.
Reports the median per setting.

    python bench/diagnostics/smol_ab.py --model runs/models/smollm2 [--rounds 3] [--gen 64]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

SETTINGS = {
    "full prompt, no shared prefix": ["learner.share_prefix=false"],
    "full prompt, shared prefix": [],
    "full prompt, shared prefix, LoRA r16": ["learner.lora_rank=16"],
    "scene prompt, shared prefix, LoRA r16": ["learner.lora_rank=16", "data.prompt_actions=scene"],
    "scene prompt, shared prefix, LoRA r16, top 10 layers": ["learner.lora_rank=16", "data.prompt_actions=scene", "learner.lora_layers=10"],
}


def main() -> None:
    import torch

    from embrl.config import load_config
    from embrl.data.rft_dataset import build_rft_samples
    from embrl.learner.policy import PolicyLearner
    from embrl.rollout.hf import HFBackend
    from embrl.samples import PromptRequest, SamplingParams

    ap = argparse.ArgumentParser()
    ap.add_argument("--model", required=True)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--gen", type=int, default=64)
    a = ap.parse_args()
    model = os.path.abspath(a.model)
    base = [f"model.path={model}", "model.build_tiny_if_missing=false", "data.action_space=eb_alfred", "data.prompt_template=eb_alfred",
            "data.prompt_max_len=3400", "rollout.n_samples_per_prompt=4", f"rollout.generate_max_len={a.gen}", "rollout.temperature=1.0",
            "rft.rollout_batch_size=1", "rft.train_batch_size=4", "rft.micro_train_batch_size=4", "learner.learning_rate=1e-5",
            "resources.use_gpu=false", "learner.backend=torch", "learner.num_gpus_per_node=1", "model.kind=qwen2"]
    src = os.path.join(ROOT, "data", "alfred", "alfred_subset_train.jsonl")
    one = os.path.join("/tmp", f"smol_ab_{os.getpid()}.jsonl")
    with open(src) as f, open(one, "w") as g:
        g.write(f.readline())
    torch.manual_seed(0)
    engine = HFBackend(model, load_config(None, base).model, "cpu")
    groups, learners = {}, {}
    for name, over in SETTINGS.items():
        cfg = load_config(None, base + over)
        row = [r for r in build_rft_samples(one, cfg, tokenizer_path=model, progress=False)[0] if r["step"] == 0][0]
        req = PromptRequest((0, 0), row["id"], row["message"], row["label"], 4, 1234)
        groups[name] = (req, cfg)
        learners[name] = PolicyLearner(model, cfg, total_steps=10)
    params = SamplingParams(1.0, 1.0, -1, a.gen)
    # one fixed set of responses (the full prompt's) for every learner setting of that prompt, so only the lever differs
    times = {n: {"generate": [], "logprobs": [], "train": []} for n in SETTINGS}
    samples = {}
    for r in range(a.rounds):
        done = {}  # the engine's cost depends on the prompt only: one generate per distinct prompt and round
        for name, (req, cfg) in groups.items():
            if req.message not in done:
                t = time.time()
                done[req.message] = (engine.generate([req], params, 0)[0], time.time() - t)
            g, dt = done[req.message]
            times[name]["generate"].append(dt)
            if name not in samples:
                samples[name] = g.samples
                for i, s in enumerate(samples[name]):
                    s.advantage = 1.0 if i % 2 else -1.0
            ss = samples[name]
            lr = learners[name]
            t = time.time()
            old = lr.logprobs(ss, 4)
            times[name]["logprobs"].append(time.time() - t)
            t = time.time()
            lr.train_round(ss, old, None, len(ss), sum(len(s.response_ids) for s in ss))
            times[name]["train"].append(time.time() - t)
            print(json.dumps({"round": r, "setting": name, "load": os.getloadavg()[0], "prompt_tokens": len(ss[0].prompt_ids),
                              **{k: round(v[-1], 1) for k, v in times[name].items()}}), flush=True)
    print("| setting | prompt tokens | generate (4 x %d tokens) | old log-probs | train | median of %d, interleaved |" % (a.gen, a.rounds))
    print("|---|---|---|---|---|---|")
    for name in SETTINGS:
        print(f"| {name} | {len(samples[name][0].prompt_ids)} | " + " | ".join(f"{statistics.median(times[name][k]):.1f}"
                                                                             for k in ("generate", "logprobs", "train")) + " | |")


if __name__ == "__main__":
    main()

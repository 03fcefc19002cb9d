"""Where the RFT learner's train pass spends its time on SmolLM2-135M: torch.profiler over one PolicyLearner.train_round,
full fine-tuning against LoRA r16 on all 30 layers and on the top 10, on the same samples (bench/diagnostics/smol_phases.py found LoRA barely faster
than a third of the matmul FLOPs would suggest). One process: the hf engine samples one group with the CPU prompt
(data.prompt_actions=scene), then each learner trains on it once untimed (warm-up) and once under the profiler.

    python bench/diagnostics/smol_profile.py --model runs/models/smollm2 [--gen 128] [--prompts 1] [--top 12]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)


# the step bench's config with its speed levers on (old log-probs from the train pass, as `train_round(samples, None, ...)`)
LEVERS = ["data.prompt_actions=scene", "learner.share_prefix=true", "resources.actor_threads=2", "rft.old_logprobs=auto"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", required=True)
    ap.add_argument("--prompts", type=int, default=1, help="prompts, 4 samples each")
    ap.add_argument("--gen", type=int, default=128, help="rollout.generate_max_len")
    ap.add_argument("--top", type=int, default=12, help="ops shown per variant")
    a = ap.parse_args()
    import torch
    from torch.profiler import ProfilerActivity, profile

    from bench.diagnostics.smol_phases import first_step_requests, step_config
    from embrl.learner.policy import PolicyLearner
    from embrl.rollout.hf import HFBackend
    from embrl.samples import SamplingParams

    model = os.path.abspath(a.model)
    out = os.path.join(ROOT, "runs", "smol_profile")
    cfg = step_config(model, a.prompts, a.gen, out, LEVERS)
    torch.set_num_threads(cfg.resources.actor_threads or 1)
    reqs = first_step_requests(cfg, model, a.prompts)
    engine = HFBackend(model, cfg.model, "cpu")
    params = SamplingParams(cfg.rollout.temperature, cfg.rollout.top_p, cfg.rollout.top_k, cfg.rollout.generate_max_len)
    samples = [s for g in engine.generate(reqs, params, 0) for s in g.samples]
    del engine
    for i, s in enumerate(samples):
        s.advantage = 1.0 if i % 2 else -1.0
    ntok = sum(len(s.response_ids) for s in samples)
    longest = max(len(s.response_ids) for s in samples)  # the rows are padded to it: the passes run len(samples) x longest
    print(f"{len(samples)} samples, prompt tokens {sorted({len(s.prompt_ids) for s in samples})}, response tokens {ntok}, "
          f"longest {longest}", flush=True)
    for name, over in (("full fine-tuning", []), ("LoRA r16, all layers", ["learner.lora_rank=16", "learner.lora_alpha=32"]),
                       # the layers below the adapters need no backward, their attention over the prompt included
                       ("LoRA r16, top 10 layers", ["learner.lora_rank=16", "learner.lora_alpha=32", "learner.lora_layers=10"])):
        learner = PolicyLearner(model, step_config(model, a.prompts, a.gen, out, LEVERS + over), total_steps=10)
        learner.train_round(samples, None, None, len(samples), ntok)  # warm-up: allocator, optimizer state
        t = time.time()
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            learner.train_round(samples, None, None, len(samples), ntok)
        wall = time.time() - t
        print(f"\n== {name}: train_round {wall:.1f} s under the profiler", flush=True)
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=a.top), flush=True)
        del learner


if __name__ == "__main__":
    main()

"""The hf engine on SmolLM2-135M-Instruct (issue 20's planner): one decode loop per request, as the engine sampled
before, against one loop for the call (grouped-head attention on CPU, the engine now). RFT prompts of the tiny test
data re-tokenized by SmolLM2 (about 2,900 tokens), 2 prompts x 4 samples, 32 new tokens, 2 threads, best of two.

    embrl model import-gguf --out runs/smol
    python -m bench.diagnostics.smol_engine runs/smol [dataset_dir]   # from the repository root
"""

from __future__ import annotations

import sys

import torch

from bench.run_all import time_engine_arms
from embrl.config import load_config
from embrl.data.rft_dataset import load_rft_dataset
from embrl.rollout.hf import HFBackend, prompt_inputs
from embrl.samples import PromptRequest, SamplingParams


def main(model_dir: str, dataset_dir: str) -> None:
    torch.set_num_threads(2)
    rows = load_rft_dataset(dataset_dir).to_list()[:2]
    eng = HFBackend(model_dir, load_config(None, ["model.kind=qwen2"]).model)
    reqs = [PromptRequest((i,), f"u{i}", r["message"], [], 4, 100 + i) for i, r in enumerate(rows)]
    plen = [len(prompt_inputs(eng.proc, r.message)["input_ids"][0]) for r in reqs]
    params = SamplingParams(1.0, 1.0, -1, 32)
    took = time_engine_arms(eng, [reqs], params, ("per request", "one call"))
    print(f"SmolLM2 hf engine, prompts {plen} tokens, 2 x 4 samples x 32 new: per request {took['per request']:.1f} s, "
          f"one call {took['one call']:.1f} s ({took['per request'] / took['one call']:.2f}x)")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2] if len(sys.argv) > 2 else sys.argv[1] + "/../data/rft-text")

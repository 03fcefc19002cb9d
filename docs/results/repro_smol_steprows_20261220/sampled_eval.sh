#!/usr/bin/env bash
# The seed-0 models of run.sh evaluated as run.sh does (EB-ALFRED's six subsets, 2 episodes each, 512 tokens, vLLM),
# but sampling at RFT's temperature 1.0 instead of greedily: are the looping plans a property of greedy decoding?
set -euo pipefail
export RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 DS_ACCELERATOR=cpu VLLM_ENABLE_V1_MULTIPROCESSING=0 \
  VLLM_CPU_KVCACHE_SPACE=${VLLM_CPU_KVCACHE_SPACE:-3} RAY_USAGE_STATS_ENABLED=0 TOKENIZERS_PARALLELISM=false
R=runs/repro_smol/seed0
for m in sft:$R/sft/model sft_sft:$R/sft_sft/model sft_rft:$R/rft/checkpoints/step_000006/model; do
  name=${m%%:*} path=${m#*:}
  .venv/bin/embrl eval --config configs/repro_smol.yaml model.path="$path" eval.policy=model eval.domain=eb_alfred \
    eval.splits=../shared/data/embodiedbench/eb_alfred_splits.json eval.src=../shared/data/alfred/alfred_valid_seen.jsonl \
    eval.max_episodes=2 eval.backend=vllm eval.temperature=1.0 eval.seed=0 eval.out=runs/repro_smol_sampled/$name
done

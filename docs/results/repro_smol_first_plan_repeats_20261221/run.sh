#!/usr/bin/env bash
# 2026-12-21: repro-smol seed 0 with each first plan twice in the SFT rows (data.sft_first_plan_repeats=2,
# data.sft_step_rows=1; configs/repro_smol.yaml at this commit). The shared SFT model trains again from SmolLM2;
# the base evaluation is the earlier run's (same model, episodes and settings: copy runs/<old>/seed0/eval/base to
# runs/repro_smol/seed0/eval/base first, or let it evaluate again).
#   STAGE=sft   base + SFT only (train, evaluate)
#   STAGE=rest  SFT->SFT and SFT->RFT on that SFT model, and every evaluation (repro.reuse keeps what is done)
# Run from the repository root on an idle machine.
set -euo pipefail
export RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 DS_ACCELERATOR=cpu VLLM_ENABLE_V1_MULTIPROCESSING=0 \
  VLLM_CPU_KVCACHE_SPACE=${VLLM_CPU_KVCACHE_SPACE:-3} RAY_USAGE_STATS_ENABLED=0 TOKENIZERS_PARALLELISM=false
EB=../shared/data/embodiedbench
STAGE=${STAGE:-sft}
stamp() { echo "== $(date -u +%H:%M:%S) $*"; }
args=(--config configs/repro_smol.yaml model.path=runs/models/smollm2 repro.eval_splits=$EB/eb_alfred_splits.json
      repro.eval_src=../shared/data/alfred/alfred_valid_seen.jsonl "repro.seeds=[0]" repro.reuse=true)
if [ "$STAGE" = sft ]; then
  stamp base and sft
  .venv/bin/embrl repro mini "${args[@]}" "repro.models=[base,sft]"
else
  stamp sft_sft and sft_rft
  .venv/bin/embrl repro mini "${args[@]}"
fi
stamp done

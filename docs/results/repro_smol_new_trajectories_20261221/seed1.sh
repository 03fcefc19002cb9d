#!/usr/bin/env bash
# After rest.sh (seed 0): the same comparison for seed 1 (SFT->SFT's data order, RFT's sampling and learner seed),
# from the same SFT model, and one table over seeds 0-1. Seed 0's evaluations are reused (repro.reuse); base and SFT
# are greedy evaluations of one shared model, so their seed-0 records stand for every seed: they are copied in from
# the spread evaluation (base) and run.sh (SFT), which ran with the same episodes and settings.
# SEEDS and MODELS (defaults 0,1 and base,sft,sft_sft,sft_rft) widen or narrow it: SEEDS=0,1,2 MODELS=base,sft,sft_sft
# adds seed 2's SFT->SFT alone.
set -euo pipefail
export RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 DS_ACCELERATOR=cpu VLLM_ENABLE_V1_MULTIPROCESSING=0 \
  VLLM_CPU_KVCACHE_SPACE=${VLLM_CPU_KVCACHE_SPACE:-3} RAY_USAGE_STATS_ENABLED=0 TOKENIZERS_PARALLELISM=false
OUT=runs/repro_smol_new100
E=$OUT/repro/seed0/eval
mkdir -p $E
[ -e $E/base ] || cp -r runs/repro_smol/seed0/eval/base $E/base
[ -e $E/sft ] || cp -r $OUT/eval $E/sft
echo "== $(date -u +%H:%M:%S) repro seeds ${SEEDS:-0,1}, models ${MODELS:-base,sft,sft_sft,sft_rft}"
.venv/bin/embrl repro mini --config configs/repro_smol.yaml repro.sft_model=$OUT/sft/model repro.out_dir=$OUT/repro \
  repro.eval_splits=../shared/data/embodiedbench/eb_alfred_splits.json repro.eval_src=../shared/data/alfred/alfred_valid_seen.jsonl \
  rollout.backend=vllm rollout.enable_prefix_caching=true eval.backend=vllm "repro.seeds=[${SEEDS:-0,1}]" repro.reuse=true \
  "repro.models=[${MODELS:-base,sft,sft_sft,sft_rft}]" rft.max_steps=${RFT_STEPS:-6}
echo "== $(date -u +%H:%M:%S) done"

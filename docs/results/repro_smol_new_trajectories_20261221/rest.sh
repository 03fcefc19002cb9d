#!/usr/bin/env bash
# After run.sh: SFT->SFT and SFT->RFT from the model of run.sh (repro.sft_model), on the preset's 16 extra
# trajectories (pick_trajectories.py kept the shipped subset out of the 100, so none of them was trained on), each evaluated on
# the same 30 spread episodes. RFT_STEPS (default the preset's 6) bounds the RFT stage.
set -euo pipefail
export RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 DS_ACCELERATOR=cpu VLLM_ENABLE_V1_MULTIPROCESSING=0 \
  VLLM_CPU_KVCACHE_SPACE=${VLLM_CPU_KVCACHE_SPACE:-3} RAY_USAGE_STATS_ENABLED=0 TOKENIZERS_PARALLELISM=false
OUT=runs/repro_smol_new100
echo "== $(date -u +%H:%M:%S) repro"
.venv/bin/embrl repro mini --config configs/repro_smol.yaml repro.sft_model=$OUT/sft/model repro.out_dir=$OUT/repro \
  repro.eval_splits=../shared/data/embodiedbench/eb_alfred_splits.json repro.eval_src=../shared/data/alfred/alfred_valid_seen.jsonl \
  rollout.backend=vllm rollout.enable_prefix_caching=true eval.backend=vllm "repro.seeds=[0]" repro.reuse=true "repro.models=[sft_sft,sft_rft]" rft.max_steps=${RFT_STEPS:-6}
echo "== $(date -u +%H:%M:%S) done"

#!/usr/bin/env bash
# 2026-12-21, after docs/results/repro_smol_object_finds_20261220/run.sh (it reads runs/repro_smol):
#   STAGE=eval   every seed-0 model of runs/repro_smol on 5 spread episodes per subset (that run.sh again, at this
#                commit's configs/repro_smol.yaml: repro.reuse evaluates the models again, since their summaries took
#                the first 2)
#   STAGE=first  one more LoRA SFT epoch of the SFT model on its 99 first-plan rows only (no history), the preset's SFT
#                settings with one row a micro-batch (these rows share no prefix; 4 padded rows ran out of memory);
#                then bench.diagnostics.sft_first_action on the 63 extra rows and the spread evaluation of that model
# Run from the repository root on an idle machine.
set -euo pipefail
export RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 DS_ACCELERATOR=cpu VLLM_ENABLE_V1_MULTIPROCESSING=0 \
  VLLM_CPU_KVCACHE_SPACE=${VLLM_CPU_KVCACHE_SPACE:-3} RAY_USAGE_STATS_ENABLED=0 TOKENIZERS_PARALLELISM=false
EB=../shared/data/embodiedbench
STAGE=${STAGE:-first}
OUT=runs/repro_smol_first_plans
stamp() { echo "== $(date -u +%H:%M:%S) $*"; }
if [ "$STAGE" = eval ]; then
  bash docs/results/repro_smol_object_finds_20261220/run.sh
  exit
fi
mkdir -p $OUT/rows
grep -v '## The action history' runs/repro_smol/data/sft_rows/sft.jsonl > $OUT/rows/sft.jsonl
stamp sft "$(wc -l < $OUT/rows/sft.jsonl) rows"
.venv/bin/embrl sft --config configs/repro_smol.yaml model.path=runs/repro_smol/seed0/sft/model \
  sft.dataset=$OUT/rows sft.output_dir=$OUT sft.seed=1 sft.group_by_prompt=false \
  sft.per_device_batch_size=1 sft.grad_accum_steps=8
stamp first actions
PYTHONPATH=. .venv/bin/python -m bench.diagnostics.sft_first_action --model runs/repro_smol/seed0/sft/model --model $OUT/model \
  --rows runs/repro_smol/data/extra_rows | tee $OUT/first_actions.jsonl
stamp eval
.venv/bin/embrl eval --config configs/repro_smol.yaml model.path=$OUT/model eval.policy=model eval.out=$OUT/eval \
  eval.src=../shared/data/alfred/alfred_valid_seen.jsonl eval.splits=$EB/eb_alfred_splits.json \
  eval.max_episodes=5 eval.backend=vllm
stamp done

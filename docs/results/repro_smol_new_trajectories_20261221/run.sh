#!/usr/bin/env bash
# 2026-12-21, after docs/results/repro_smol_spread_eval_20261221/run.sh (it reads runs/repro_smol's seed-0 SFT model):
# one more LoRA SFT epoch of the preset's SFT model on 100 ALFRED train trajectories it has not seen (pick_trajectories.py: from
# ../shared's train split, not in the shipped subset, no task directory of valid_seen), rendered with the preset's data
# settings; the preset's SFT settings otherwise. Then the spread evaluation and the teacher-forced benches.
#   STAGE=sft|eval|bench|all (all: in that order)
# Needs runs/repro_smol (the preset's seed-0 run: seed0/sft/model, data/extra_rows) and, for the bench stage,
# runs/repro_smol_first_plans/eval (docs/results/repro_smol_spread_eval_20261221/run.sh STAGE=first).
# Run from the repository root on an idle machine.
set -euo pipefail
export RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 DS_ACCELERATOR=cpu VLLM_ENABLE_V1_MULTIPROCESSING=0 \
  VLLM_CPU_KVCACHE_SPACE=${VLLM_CPU_KVCACHE_SPACE:-3} RAY_USAGE_STATS_ENABLED=0 TOKENIZERS_PARALLELISM=false
EB=../shared/data/embodiedbench
HERE=docs/results/repro_smol_new_trajectories_20261221
STAGE=${STAGE:-all}
OUT=runs/repro_smol_new100
stamp() { echo "== $(date -u +%H:%M:%S) $*"; }
if [ "$STAGE" = sft ] || [ "$STAGE" = all ]; then
  mkdir -p $OUT
  PYTHONPATH=. .venv/bin/python $HERE/pick_trajectories.py $OUT/trajectories.jsonl
  .venv/bin/embrl data sft-expert --src $OUT/trajectories.jsonl --out $OUT/rows --config configs/repro_smol.yaml
  stamp sft "$(wc -l < $OUT/rows/sft.jsonl) rows"
  .venv/bin/embrl sft --config configs/repro_smol.yaml model.path=runs/repro_smol/seed0/sft/model \
    sft.dataset=$OUT/rows sft.output_dir=$OUT/sft sft.seed=1
fi
if [ "$STAGE" = eval ] || [ "$STAGE" = all ]; then
  stamp eval
  .venv/bin/embrl eval --config configs/repro_smol.yaml model.path=$OUT/sft/model eval.policy=model eval.out=$OUT/eval \
    eval.src=../shared/data/alfred/alfred_valid_seen.jsonl eval.splits=$EB/eb_alfred_splits.json \
    eval.max_episodes=5 eval.backend=vllm
fi
if [ "$STAGE" = bench ] || [ "$STAGE" = all ]; then
  stamp bench
  PYTHONPATH=. .venv/bin/python -m bench.diagnostics.eval_first_action --eval runs/repro_smol_first_plans/eval --eval $OUT/eval \
    --src ../shared/data/alfred/alfred_valid_seen.jsonl --expert-find object | tee $OUT/eval_first_actions.txt
  PYTHONPATH=. .venv/bin/python -m bench.diagnostics.sft_first_action --model runs/repro_smol/seed0/sft/model --model $OUT/sft/model \
    --rows runs/repro_smol/data/extra_rows | tee $OUT/first_actions.jsonl
fi
stamp done

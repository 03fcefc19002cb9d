#!/usr/bin/env bash
# 2026-12-21: repro-smol seed 0 with each first plan twice in the SFT rows (data.sft_first_plan_repeats=2,
# data.sft_step_rows=1 over configs/repro_smol.yaml; the run itself had them in the preset, at 03a00e9, and wrote to
# runs/repro_smol, renamed afterwards). The shared SFT model trains again from SmolLM2; the base evaluation was the
# earlier run's (same model, episodes and settings: copy runs/repro_smol/seed0/eval/base into $OUT/seed0/eval/ first,
# or let it evaluate again).
#   STAGE=sft   base + SFT only (train, evaluate)
#   STAGE=rft   SFT->RFT on that SFT model and its evaluation (base and SFT kept)
#   STAGE=rest  SFT->SFT too, and every evaluation (repro.reuse keeps what is done)
#   STAGE=bench the preset's SFT model (runs/repro_smol) against this one and the first-plan experiment's
#               (docs/results/repro_smol_spread_eval_20261221), teacher-forced on the preset's 63 SFT->SFT rows, and
#               the first actions of the evaluated episodes
# Run from the repository root on an idle machine.
set -euo pipefail
export RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 DS_ACCELERATOR=cpu VLLM_ENABLE_V1_MULTIPROCESSING=0 \
  VLLM_CPU_KVCACHE_SPACE=${VLLM_CPU_KVCACHE_SPACE:-3} RAY_USAGE_STATS_ENABLED=0 TOKENIZERS_PARALLELISM=false
EB=../shared/data/embodiedbench
STAGE=${STAGE:-sft}
stamp() { echo "== $(date -u +%H:%M:%S) $*"; }
OUT=runs/repro_smol_first_plan_repeats2
args=(--config configs/repro_smol.yaml model.path=runs/models/smollm2 repro.out_dir=$OUT data.sft_first_plan_repeats=2 data.sft_step_rows=1 repro.eval_splits=$EB/eb_alfred_splits.json
      repro.eval_src=../shared/data/alfred/alfred_valid_seen.jsonl "repro.seeds=[0]" repro.reuse=true)
if [ "$STAGE" = bench ]; then
  A=runs/repro_smol/seed0/sft/model B=$OUT/seed0/sft/model C=runs/repro_smol_first_plans/model
  PYTHONPATH=. .venv/bin/python -m bench.diagnostics.sft_first_action --model $A --model $B --rows runs/repro_smol/data/extra_rows
  PYTHONPATH=. .venv/bin/python -m bench.diagnostics.sft_plan_end --model $A --model $B --model $C --rows runs/repro_smol/data/extra_rows
  PYTHONPATH=. .venv/bin/python -m bench.diagnostics.eval_first_action --src ../shared/data/alfred/alfred_valid_seen.jsonl \
    --eval $OUT/seed0/eval/sft --eval runs/repro_smol_first_plans/eval
elif [ "$STAGE" = sft ]; then
  stamp base and sft
  .venv/bin/embrl repro mini "${args[@]}" "repro.models=[base,sft]"
elif [ "$STAGE" = rft ]; then
  stamp sft_rft
  .venv/bin/embrl repro mini "${args[@]}" "repro.models=[base,sft,sft_rft]"
else
  stamp sft_sft and sft_rft
  .venv/bin/embrl repro mini "${args[@]}"
fi
stamp done

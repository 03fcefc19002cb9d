#!/usr/bin/env bash
# The 256-wide planner's table (docs/experiments.md, "The 256-wide planner") rerun under EmbodiedBench's protocol: the same
# recipe as 2026-12-13 (warm-up on prompt tails, grouped full-prompt SFT, then the 3-seed repro), every stage
# rendered and evaluated with data.protocol / eval.protocol=embodiedbench (EmbodiedBench's prompt files from
# ../shared, n_shot 0 as make repro-mini). Run from the repository root; writes under runs/.
set -euo pipefail
# SEEDS overrides the config's three seeds, e.g. SEEDS="[0,1]" (the whole run took 2 h 6 min on 2 idle cores)
SEEDS=${SEEDS:-[0,1,2]}
EB=../shared/data/embodiedbench
TRAIN=../shared/data/alfred/alfred_train.jsonl
PROTO="data.protocol=embodiedbench data.prompt_dir=$EB data.n_shot=0 data.prompt_max_len=3600"
EVAL="eval.protocol=embodiedbench eval.prompt_dir=$EB eval.n_shot=0"
CFG=configs/cpu_planner.yaml
embrl() { python -m launch.cli "$@"; }
stamp() { echo "== $(date -u +%H:%M:%S) $*"; }

stamp rows
embrl data sft-expert --src $TRAIN --out runs/rows --config $CFG data.sft_replan_rows=2 data.annotation=all $PROTO
embrl model tiny --kind qwen2 --out runs/base --config $CFG
# stage B's rows: all rows of 700 random trajectories; the extra pool: train trajectories stage B did not see
python - "$TRAIN" <<'PY'
import json, os, random, sys
rows = [json.loads(l) for l in open("runs/rows/sft.jsonl")]
ids = sorted({r["task_id"] for r in rows})
random.Random(7).shuffle(ids)
keep = set(ids[:700])
os.makedirs("runs/rowsB", exist_ok=True)
with open("runs/rowsB/sft.jsonl", "w") as f:
    n = sum(f.write(json.dumps(r) + "\n") > 0 for r in rows if r["task_id"] in keep)
trajs = [l for l in open(sys.argv[1]) if l.strip()]
pool = [l for l in trajs if "{task_dir}/{trial}".format(**json.loads(l)) not in keep]
random.Random(9).shuffle(pool)
open("runs/extra_pool.jsonl", "w").writelines(pool)
print(f"stage B: {n} rows of {len(keep)} trajectories; extra pool {len(pool)} of {len(trajs)} trajectories")
PY
stamp sftA
embrl sft --config $CFG model.path=runs/base sft.dataset=runs/rows sft.output_dir=runs/sftA $PROTO \
  "sft.user_from='## Now the human instruction is:'" sft.per_device_batch_size=16 sft.num_train_epochs=0.18 \
  sft.eval_fraction=0.01 sft.warmup_ratio=0.02 sft.learning_rate=1e-3 sft.max_samples=null
stamp sftB
embrl sft --config $CFG model.path=runs/sftA/model sft.dataset=runs/rowsB sft.output_dir=runs/sftB $PROTO \
  sft.group_by_prompt=true sft.per_device_batch_size=8 sft.num_train_epochs=0.25 sft.eval_fraction=0.01 \
  sft.warmup_ratio=0.0 sft.learning_rate=5e-4 sft.max_samples=null
stamp repro
embrl repro mini --config $CFG repro.out_dir=runs/repro repro.sft_model=runs/sftB/model \
  repro.base_model=runs/base repro.extra_src=runs/extra_pool.jsonl repro.extra_trajectories=60 \
  data.src=$TRAIN data.sft_replan_rows=2 $PROTO $EVAL \
  repro.eval_src=../shared/data/alfred/alfred_valid_seen.jsonl repro.eval_splits=$EB/eb_alfred_splits.json \
  repro.eval_episodes_per_subset=4 eval.max_new_tokens=256 \
  sft.num_train_epochs=1 sft.per_device_batch_size=8 sft.learning_rate=3e-4 sft.warmup_ratio=0.0 \
  rft.max_steps=6 rft.max_generation_rounds=6 rollout.generate_max_len=160 learner.learning_rate=1e-4 \
  filter.metric=mean_accuracy filter.lower=0.001 filter.upper=0.99 repro.reuse=true "repro.seeds=$SEEDS"
stamp done

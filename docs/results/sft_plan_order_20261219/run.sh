#!/usr/bin/env bash
# Does SmolLM2 learn the action ids when each plan step names the action before its id (data.sft_plan_order)?
# The same LoRA SFT (configs/repro_smol.yaml: top 10 layers, r16, 5e-4 cosine, 1 row x 4 accumulated) on the rows of
# the same 60 shipped train trajectories (seeded shuffle; first-step + 1 replan row each), one epoch, in either order;
# then teacher-forced accuracy (bench/diagnostics/sft_id_accuracy.py) on 20 first-step rows of 20 other trajectories.
# Run from the repository root after `embrl model import-gguf --out runs/models/smollm2`.
set -euo pipefail
OUT=${OUT:-runs/probe_order}
TRAIN_N=${TRAIN_N:-60}   # training trajectories per order (the held-out 20 follow them in the shuffle)
CFG=configs/repro_smol.yaml
for order in id_first name_first; do
  python -m launch.cli data sft-expert --src data/alfred/alfred_subset_train.jsonl --out $OUT/rows_$order --config $CFG \
    data.sft_plan_order=$order > /dev/null 2>&1
  python - "$OUT" "$order" "$TRAIN_N" <<'PY'
import json, os, random, sys
out, order, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
rows = [json.loads(l) for l in open(f"{out}/rows_{order}/sft.jsonl")]
ids = sorted({r["task_id"] for r in rows})
random.Random(3).shuffle(ids)
train, held = set(ids[:n]), ids[n:n + 20]
for name, keep in (("train", [r for r in rows if r["task_id"] in train]),
                   ("held", [r for r in rows if r["task_id"] in held and "replan_from" not in r])):
    os.makedirs(f"{out}/{name}_{order}", exist_ok=True)
    with open(f"{out}/{name}_{order}/sft.jsonl", "w") as f:
        f.writelines(json.dumps(r) + "\n" for r in keep)
    print(order, name, len(keep), "rows")
PY
done
for order in id_first name_first; do
  echo "== $(date -u +%H:%M:%S) sft $order"
  python -m launch.cli sft --config $CFG model.path=runs/models/smollm2 sft.dataset=$OUT/train_$order \
    sft.output_dir=$OUT/sft_$order sft.max_samples=null sft.num_train_epochs=1 > $OUT/sft_$order.log 2>&1
done
echo "== $(date -u +%H:%M:%S) accuracy"
for order in id_first name_first; do
  python -m bench.diagnostics.sft_id_accuracy --model runs/models/smollm2 --model $OUT/sft_$order/model --rows $OUT/held_$order --n 20 \
    | sed "s/^/$order held: /"
  python -m bench.diagnostics.sft_id_accuracy --model $OUT/sft_$order/model --rows $OUT/train_$order --n 20 | sed "s/^/$order train: /"
done
echo "== $(date -u +%H:%M:%S) done"

"""100 ALFRED train trajectories the shipped subset does not hold, spread over task types (sorted by type and id,
then taken at even strides as the repro takes its spread rows), none sharing a task directory with valid_seen. Writes
JSON lines to argv[1]. Run with PYTHONPATH=. from the repository root."""
import json
import sys

from launch.repro import _evenly

SHARED = "../shared/data/alfred"
taken = {json.loads(line)["task_id"] for line in open("data/alfred/alfred_subset_train.jsonl")}
seen_dirs = {json.loads(line)["task_dir"] for line in open(f"{SHARED}/alfred_valid_seen.jsonl")}
rows = [json.loads(line) for line in open(f"{SHARED}/alfred_train.jsonl")]
pool = sorted((r for r in rows if r["task_id"] not in taken and r["task_dir"] not in seen_dirs),
              key=lambda r: (r["task_type"], r["task_id"]))
pick = _evenly(pool, 100)
with open(sys.argv[1], "w") as f:
    for r in pick:
        f.write(json.dumps(r) + "\n")
print(f"{len(rows)} train, {len(taken)} in the shipped subset, {len(pool)} in the pool, {len(pick)} picked")

"""What an evaluated planner did first, per episode, against the expert's plan of the same task: the first action it
executed is the expert's first, a later step of the expert's plan (the plan started in the middle), or other; and how
many of its invalid actions were put-downs with empty hands (what a plan that skips its pick-ups ends in). Reads the
episode records `embrl eval` writes; no model runs.

    python -m bench.diagnostics.eval_first_action --eval runs/repro_smol/seed0/eval/sft [--eval ...] \
        --src ../shared/data/alfred/alfred_valid_seen.jsonl [--expert-find object]

`--expert-find object` (the default) is the expert the SmolLM2 SFT rows were written with (`data.expert_find`).
"""

from __future__ import annotations

import argparse
import glob
import json
import os
from collections import Counter
from typing import Dict, Iterable, List

from embrl.envs.episode import ExpertError, build_episode
from embrl.evaluation.tasks import _records

EMPTY_HANDS = "not holding any object"


def expert_names(rec: dict, protocol: str, expert_find: str) -> List[str]:
    ep = build_episode(rec, protocol=protocol, expert_find=expert_find)
    space = ep.make_env(render=False).action_space
    return [space.name_of(space.id_of(a)) for a in ep.expert_actions]


def first_action_kind(trajectory: List[dict], plan: List[str]) -> str:
    if not trajectory:
        return "no_action"
    first = trajectory[0]["action_name"]
    if plan and first == plan[0]:
        return "expert_first"
    return "a_later_step" if first in plan[1:] else "other"


def tally(episodes: Iterable[dict], records: Dict[str, dict], expert_find: str = "object") -> Dict[str, int]:
    c: Counter = Counter()
    for e in episodes:
        rec = records.get(e["task"])
        if rec is None:
            raise ValueError(f"episode {e['subset']}/{e['index']}: task {e['task']} is not in --src")
        try:
            plan = expert_names(rec, e.get("protocol", "embrl_v0"), expert_find)
        except ExpertError as err:
            raise ValueError(f"episode {e['subset']}/{e['index']}: the expert plan of {e['task']} cannot be built: {err}") from err
        traj = e.get("trajectory") or []
        c["episodes"] += 1
        c[first_action_kind(traj, plan)] += 1
        c["success"] += int(e.get("task_success", 0) > 0)
        invalid = [s for s in traj if not s.get("success")]
        c["invalid_actions"] += len(invalid)
        c["empty_hand_put_downs"] += sum(EMPTY_HANDS in s.get("env_feedback", "") for s in invalid)
        c["unreadable_answers"] += int(e.get("planner_output_error", 0))
    return dict(c)


def read_episodes(eval_dir: str) -> List[dict]:
    files = sorted(glob.glob(os.path.join(eval_dir, "episodes", "*", "*.json")))
    if not files:
        raise FileNotFoundError(f"{eval_dir}: no episode records under episodes/<subset>/ (an `embrl eval` eval.out)")
    out = []
    for f in files:
        with open(f) as fh:
            out.append(json.load(fh))
    summary = os.path.join(eval_dir, "summary.json")
    if os.path.isfile(summary):
        with open(summary) as fh:
            n = json.load(fh).get("episodes")
        if n is not None and n != len(out):  # embrl eval before f09a707 left an earlier evaluation's records beside its own
            raise ValueError(f"{eval_dir}: {len(out)} episode records but summary.json counts {n}: records of another "
                             "evaluation are mixed in; evaluate again into an empty eval.out")
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--eval", required=True, action="append", help="an eval.out directory; repeat to compare")
    ap.add_argument("--src", required=True, help="the ALFRED trajectories the evaluation read (eval.src)")
    ap.add_argument("--expert-find", default="object", choices=["object", "receptacle"])
    a = ap.parse_args()
    records = _records(a.src)
    for d in a.eval:
        print(json.dumps({"eval": d, **tally(read_episodes(d), records, a.expert_find)}), flush=True)


if __name__ == "__main__":
    main()

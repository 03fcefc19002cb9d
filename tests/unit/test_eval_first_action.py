"""bench/diagnostics/eval_first_action.py: the first executed action of each evaluated episode against the expert's plan."""

import json

import pytest

from bench.diagnostics.eval_first_action import expert_names, read_episodes, tally
from embrl.evaluation.tasks import _records
from tests.conftest import SUBSET_VALID

EMPTY = "Last action is invalid. The robot is not holding any object."
OK = "Last action executed successfully."


def _step(name, ok=True, feedback=None):
    return {"action_id": 0, "action_name": name, "env_feedback": feedback or (OK if ok else "Last action is invalid."), "success": ok}


def test_first_actions_are_sorted_against_the_expert_plan_and_empty_hand_put_downs_counted(tmp_path):
    records = _records(SUBSET_VALID)
    uid, rec = sorted(records.items())[0]
    plan = expert_names(rec, "embrl_v0", "object")
    assert len(plan) >= 3 and plan[0].startswith("find a ")
    put = "put down the object in hand"
    trajectories = [
        [_step(plan[0]), _step(put, False, EMPTY)],  # the expert's first
        [_step(plan[2]), _step(put, False, EMPTY), _step(put, False, EMPTY)],  # starts in the middle
        [_step("find a Spaceship", False)],  # neither
        [],  # the answer never parsed
    ]
    eps = [{"task": uid, "subset": "base", "index": i, "protocol": "embrl_v0", "trajectory": t, "task_success": float(i == 0),
            "planner_output_error": int(not t)} for i, t in enumerate(trajectories)]
    got = tally(eps, records)
    assert got == {"episodes": 4, "expert_first": 1, "a_later_step": 1, "other": 1, "no_action": 1, "success": 1,
                   "invalid_actions": 4, "empty_hand_put_downs": 3, "unreadable_answers": 1}
    with pytest.raises(ValueError, match="not in --src"):
        tally([dict(eps[0], task="nowhere/trial_x")], records)

    out = tmp_path / "eval"
    (out / "episodes" / "base").mkdir(parents=True)
    for e in eps:
        (out / "episodes" / "base" / f"{e['index']:03d}__x.json").write_text(json.dumps(e))
    (out / "summary.json").write_text(json.dumps({"episodes": 4}))
    assert tally(read_episodes(str(out)), records) == got
    (out / "summary.json").write_text(json.dumps({"episodes": 3}))  # a stale record of another evaluation
    with pytest.raises(ValueError, match="4 episode records but summary.json counts 3"):
        read_episodes(str(out))
    with pytest.raises(FileNotFoundError, match="no episode records"):
        read_episodes(str(tmp_path))

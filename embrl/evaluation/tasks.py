"""Evaluation task sets: plain ALFRED trajectories (a `base`-style set) or EmbodiedBench's EB-ALFRED subsets
(read from the user's copy of `eb_alfred_splits.json`; embrl does not ship it)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Dict, List, Optional, Tuple

from embrl.data.alfred import ConversionReport, read_trajectories
from embrl.errors import ConfigError, InputError
from embrl.safe_io import read_json, warn


@dataclass
class EvalTask:
    subset: str
    index: int
    uid: str  # task_dir/trial
    instruction: str
    record: dict


# the task types the symbolic environment scores (embrl/envs/alfred_goals.py); another one would fail mid-evaluation
TASK_TYPES = ("pick_and_place_simple", "pick_clean_then_place_in_recep", "pick_heat_then_place_in_recep",
              "pick_cool_then_place_in_recep", "pick_and_place_with_movable_recep", "pick_two_obj_and_place",
              "look_at_obj_in_light")
_TARGETS = ("object_target", "parent_target", "mrecep_target", "toggle_target")


def _json_type(value) -> str:
    return {str: "a string", list: "a list", dict: "a JSON object", bool: "a boolean", int: "a number", float: "a number",
            type(None): "null"}.get(type(value), type(value).__name__)


def task_problem(rec: dict) -> Optional[str]:
    """Why the environment cannot run this trajectory as input (a field of the wrong type, an unknown task type);
    None when it can. A plan the symbolic scene cannot execute is not found here: that episode is recorded failed."""
    if rec["task_type"] not in TASK_TYPES:
        return f"unknown task type {rec['task_type']!r} (known: {', '.join(TASK_TYPES)})"
    p = rec["pddl_params"]
    for key in _TARGETS:
        if key in p and not isinstance(p[key], str):
            return f"field 'pddl_params.{key}' must be a string, got {_json_type(p[key])}"
    if not isinstance(p.get("object_sliced", False), bool):
        return f"field 'pddl_params.object_sliced' must be a boolean, got {_json_type(p['object_sliced'])}"
    for i, step in enumerate(rec["high_pddl"]):
        da = step.get("discrete_action")
        if not (isinstance(da, dict) and isinstance(da.get("action"), str) and isinstance(da.get("args", []), list)
                and all(isinstance(x, str) for x in da.get("args", []))):
            return f"field 'high_pddl[{i}].discrete_action' needs a string 'action' and a list of strings 'args'"
    for i, tog in enumerate((rec["scene"] or {}).get("object_toggles") or []):
        if not (isinstance(tog, dict) and isinstance(tog.get("objectType", ""), str)):
            return f"field 'scene.object_toggles[{i}]' must be a JSON object with a string 'objectType'"
    for i, ann in enumerate(rec["anns"]):
        if not isinstance(ann.get("task_desc", ""), str):
            return f"field 'anns[{i}].task_desc' must be a string, got {_json_type(ann['task_desc'])}"
    return None


def _records(src: str) -> Dict[str, dict]:
    """The readable trajectories by uid, in the shape build_episode takes (online RFT and tools read them too)."""
    return _read_records(src)[0]


def _read_records(src: str) -> Tuple[Dict[str, dict], Dict[str, str], List[str]]:
    """The trajectories by uid, the reason each unusable one cannot run (`file:line: why`), and the rows that could
    not be read at all."""
    report = ConversionReport()
    out, bad = {}, {}
    for t in read_trajectories(src, report):
        rec = {"task_dir": t.task_dir, "trial": t.trial, "task_type": t.task_type, "pddl_params": t.pddl_params,
               "scene": t.scene, "anns": t.anns, "high_pddl": t.high_pddl}
        out[t.uid] = rec
        problem = task_problem(rec)
        if problem:
            bad[t.uid] = f"{t.source}: {problem}"
    return out, bad, report.errors


def warn_skipped(errors: List[str], shown: int = 20) -> None:
    for e in errors[:shown]:
        warn(f"skipped {e}")
    if len(errors) > shown:
        warn(f"skipped {len(errors) - shown} more bad tasks")


def picked(n_rows: int, n: Optional[int], pick: str = "first") -> List[int]:
    """The indices of the rows an evaluation takes: all, the first n, or n spread evenly from the first row on."""
    if not n or n >= n_rows:
        return list(range(n_rows))
    return [i * n_rows // n for i in range(n)] if pick == "spread" else list(range(n))


def _read_splits(splits: str) -> dict:
    if not os.path.isfile(splits):
        raise ConfigError(f"'eval.splits' file not found: {splits}")
    data = read_json(splits)
    if not isinstance(data, dict):
        raise InputError(f"{splits}: must map subset names to lists of tasks, it holds {_json_type(data)}")
    return data


def _split_task_problem(t, recs: Dict[str, dict], bad: Dict[str, str], src: str) -> Optional[str]:
    if not isinstance(t, dict):
        return f"not a JSON object (it is {_json_type(t)})"
    for key in ("task", "instruction"):
        if not isinstance(t.get(key), str):
            return f"field '{key}' must be a string, got {_json_type(t.get(key))}"
    if t["task"] in bad:
        return f"trajectory {t['task']}: {bad[t['task']]}"
    if t["task"] not in recs:
        return f"trajectory {t['task']} is not in {src}"
    return None


def load_tasks(src: Optional[str], splits: Optional[str], subsets: List[str], max_episodes: Optional[int],
               pick: str = "first") -> List[EvalTask]:
    """The tasks to evaluate; bad ones (a row that cannot be read or run, a subset entry of the wrong shape) are
    skipped with a warning each, and InputError is raised when none is left."""
    if not src:
        raise ConfigError("'eval.src' must name ALFRED trajectories (JSON lines or tree); with 'eval.splits' they are the valid_seen ones")
    recs, bad, errors = _read_records(src)
    skipped = list(errors)
    tasks: List[EvalTask] = []
    if splits:
        data = _read_splits(splits)
        for name in subsets or list(data):
            if name not in data:
                raise ConfigError(f"'eval.subsets' names '{name}', which {splits} does not have (it has {', '.join(data)})")
            entries = data[name]
            if not isinstance(entries, list):
                raise InputError(f"{splits}: subset '{name}' must be a list of {{\"task\", \"instruction\"}} objects, "
                                 f"it is {_json_type(entries)}")
            good = []
            for i, t in enumerate(entries):
                problem = _split_task_problem(t, recs, bad, src)
                if problem:
                    skipped.append(f"{splits}: subset '{name}' task {i}: {problem}")
                else:
                    good.append(i)
            for j in picked(len(good), max_episodes, pick):  # i: the task's place in its subset, as EmbodiedBench counts
                i = good[j]
                t = entries[i]
                tasks.append(EvalTask(name, i, t["task"], t["instruction"], recs[t["task"]]))
    else:
        ordered = sorted(recs.items())
        skipped += [bad[uid] for uid, _ in ordered if uid in bad]
        good = [i for i, (uid, _) in enumerate(ordered) if uid not in bad]  # i: the place among the trajectories read
        for j in picked(len(good), max_episodes, pick):
            i = good[j]
            uid, rec = ordered[i]
            anns = rec.get("anns") or [{"task_desc": ""}]
            tasks.append(EvalTask("base", i, uid, anns[0].get("task_desc", ""), rec))
    warn_skipped(skipped)
    if not tasks:
        raise InputError(f"no evaluation task left from {splits or src}: {len(skipped)} bad tasks (see the warnings)")
    return tasks


def load_habitat_tasks(src: Optional[str], subsets: List[str], max_episodes: Optional[int], seed: int = 0):
    """EB-Habitat's sets generated from the user's habitat configs: [(subset, index, episode)], and the in-context
    examples of the EB-Habitat prompt. No subsets named = the six evaluation sets (`train` only when named)."""
    from embrl.envs.habitat_tasks import EVAL_SUBSETS, TRAIN, generate, load_habitat

    if not src:
        raise ConfigError("'eval.habitat_src' must name EmbodiedBench's habitat config directory")
    data = load_habitat(src)
    out = []
    for name in subsets or list(EVAL_SUBSETS):
        if name not in EVAL_SUBSETS + (TRAIN,):
            raise ConfigError(f"'eval.subsets' names '{name}', not an EB-Habitat set ({', '.join(EVAL_SUBSETS + (TRAIN,))})")
        eps = generate(data, name, seed=seed)
        out += [(name, i, ep) for i, ep in enumerate(eps[: max_episodes or None])]
    return out, data.examples

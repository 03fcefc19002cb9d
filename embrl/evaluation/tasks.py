"""Evaluation task sets: plain ALFRED trajectories (a `base`-style set) or EmbodiedBench's EB-ALFRED subsets
(read from the user's copy of `eb_alfred_splits.json`; embrl does not ship it)."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from typing import Dict, List, Optional

from embrl.data.alfred import read_trajectories
from embrl.errors import ConfigError


@dataclass
class EvalTask:
    subset: str
    index: int
    uid: str  # task_dir/trial
    instruction: str
    record: dict


def _records(src: str) -> Dict[str, dict]:
    out = {}
    for t in read_trajectories(src):
        out[t.uid] = {"task_dir": t.task_dir, "trial": t.trial, "task_type": t.task_type, "pddl_params": t.pddl_params,
                      "scene": t.scene, "anns": t.anns, "high_pddl": t.high_pddl}
    return out


def picked(n_rows: int, n: Optional[int], pick: str = "first") -> List[int]:
    """The indices of the rows an evaluation takes: all, the first n, or n spread evenly from the first row on."""
    if not n or n >= n_rows:
        return list(range(n_rows))
    return [i * n_rows // n for i in range(n)] if pick == "spread" else list(range(n))


def load_tasks(src: Optional[str], splits: Optional[str], subsets: List[str], max_episodes: Optional[int],
               pick: str = "first") -> List[EvalTask]:
    if not src:
        raise ConfigError("'eval.src' must name ALFRED trajectories (JSON lines or tree); with 'eval.splits' they are the valid_seen ones")
    recs = _records(src)
    tasks: List[EvalTask] = []
    if splits:
        if not os.path.isfile(splits):
            raise ConfigError(f"'eval.splits' file not found: {splits}")
        with open(splits) as f:
            data = json.load(f)
        names = subsets or list(data)
        for name in names:
            if name not in data:
                raise ConfigError(f"'eval.subsets' names '{name}', which {splits} does not have (it has {', '.join(data)})")
            missing = [t["task"] for t in data[name] if t["task"] not in recs]
            if missing:
                raise ValueError(f"{splits}: subset '{name}' needs trajectories that {src} lacks, e.g. {missing[:3]}")
            for i in picked(len(data[name]), max_episodes, pick):  # i: the task's place in its subset, as EmbodiedBench counts
                t = data[name][i]
                tasks.append(EvalTask(name, i, t["task"], t["instruction"], recs[t["task"]]))
        return tasks
    ordered = sorted(recs.items())
    for i in picked(len(ordered), max_episodes, pick):
        uid, rec = ordered[i]
        anns = rec.get("anns") or [{"task_desc": ""}]
        tasks.append(EvalTask("base", i, uid, anns[0].get("task_desc", ""), rec))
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

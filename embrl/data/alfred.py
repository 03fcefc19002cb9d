"""Reading ALFRED expert trajectories (original tree or compact JSON lines) and decomposing them
per step into (instruction, history a_0..a_{n-1}, label a_n..a_k) in the 225-action RFT vocabulary."""

from __future__ import annotations

import glob
import hashlib
import json
import os
from collections import Counter
from dataclasses import dataclass, field
from typing import Iterator, List, Optional, Tuple

from embrl.actions import ALFRED_VERBS, ActionSpace

INFER_FROM_HELD = ("CleanObject", "HeatObject", "CoolObject")


@dataclass
class Trajectory:
    task_dir: str
    trial: str
    task_type: str
    pddl_params: dict
    anns: List[dict]  # [{task_desc, high_descs}]
    high_pddl: List[dict]
    scene: dict
    split: str = ""
    images: Optional[List[dict]] = None  # original tree only: [{high_idx, image_name}]
    source: str = ""  # "<file>:<line>" or the traj_data.json path

    @property
    def uid(self) -> str:
        return f"{self.task_dir}/{self.trial}"


@dataclass
class ConversionReport:
    errors: List[str] = field(default_factory=list)  # unreadable rows/files, named by file and line
    skipped: Counter = field(default_factory=Counter)  # reason -> trajectories skipped
    inferred: int = 0  # empty arguments filled in from the held object
    unmapped: Counter = field(default_factory=Counter)  # action names outside the action space


def _from_record(rec: dict, source: str) -> Trajectory:
    """Either the compact extract's row or an original traj_data.json."""
    if "plan" in rec:  # original ALFRED layout
        high = rec["plan"]["high_pddl"]
        anns = [{"task_desc": a.get("task_desc", ""), "high_descs": a.get("high_descs", [])} for a in rec.get("turk_annotations", {}).get("anns", [])]
        scene = rec.get("scene", {})
        parts = os.path.normpath(source).split(os.sep)
        task_dir = parts[-3] if len(parts) >= 3 else ""
        return Trajectory(task_dir, rec.get("task_id", parts[-2] if len(parts) >= 2 else ""), rec["task_type"], rec.get("pddl_params", {}),
                          anns, high, {"floor_plan": scene.get("floor_plan"), "scene_num": scene.get("scene_num"), "objects": {}},
                          split=parts[-4] if len(parts) >= 4 else "", images=rec.get("images"), source=source)
    for key in ("task_type", "high_pddl", "anns"):
        if key not in rec:
            raise KeyError(key)
    return Trajectory(rec.get("task_dir", ""), rec.get("trial", rec.get("task_id", "")), rec["task_type"], rec.get("pddl_params", {}),
                      rec["anns"], rec["high_pddl"], rec.get("scene", {}), split=rec.get("split", ""), source=source)


def read_trajectories(src: str, report: Optional[ConversionReport] = None) -> Iterator[Trajectory]:
    """Yields trajectories from a JSON-lines file or an ALFRED tree (<split>/<task_dir>/<trial>/traj_data.json).
    Malformed rows are reported (file:line, field) and skipped; the rest still convert."""
    report = report if report is not None else ConversionReport()
    if os.path.isdir(src):
        paths = sorted(glob.glob(os.path.join(src, "**", "traj_data.json"), recursive=True))
        if not paths:
            raise FileNotFoundError(f"no traj_data.json under {src}")
        for p in paths:
            try:
                with open(p) as f:
                    yield _from_record(json.load(f), p)
            except (ValueError, KeyError, TypeError) as e:
                report.errors.append(f"{p}: {_describe(e)}")
        return
    if not os.path.isfile(src):
        raise FileNotFoundError(f"ALFRED source not found: {src}")
    with open(src, encoding="utf-8") as f:
        for lineno, line in enumerate(f, 1):
            if not line.strip():
                continue
            where = f"{src}:{lineno}"
            try:
                rec = json.loads(line)
                if not isinstance(rec, dict):
                    raise TypeError("row is not a JSON object")
                yield _from_record(rec, where)
            except (ValueError, KeyError, TypeError) as e:
                report.errors.append(f"{where}: {_describe(e)}")


def _describe(e: Exception) -> str:
    if isinstance(e, KeyError):
        return f"missing field '{e.args[0]}'"
    if isinstance(e, json.JSONDecodeError):
        # some messages end in "starting at" already ("Unterminated string starting at")
        where = "column" if e.msg.endswith(" at") else "at column"
        return f"broken JSON ({e.msg} {where} {e.colno})"
    return str(e)


class TrajectoryError(ValueError):
    def __init__(self, reason: str, detail: str):
        super().__init__(detail)
        self.reason = reason


def rft_actions(traj: Trajectory, report: Optional[ConversionReport] = None) -> List[str]:
    """ALFRED high-level plan -> RFT action names. PutObject[x, r] -> `put x` (the held object); an empty
    argument of clean/heat/cool is the held object; NoOp ends the plan."""
    report = report if report is not None else ConversionReport()
    actions: List[str] = []
    held: Optional[str] = None
    for i, step in enumerate(traj.high_pddl):
        try:
            verb = step["discrete_action"]["action"]
            args = list(step["discrete_action"].get("args", []))
        except (KeyError, TypeError) as e:
            raise TrajectoryError("malformed_step", f"{traj.source}: high_pddl[{i}] has no discrete_action.action") from e
        if verb == "NoOp":
            break
        if verb not in ALFRED_VERBS:
            raise TrajectoryError("unknown_verb", f"{traj.source}: high_pddl[{i}] has unknown verb '{verb}'")
        obj = (args[0] if args else "").strip().lower()
        if not obj and verb in INFER_FROM_HELD and held:
            obj = held
            report.inferred += 1
        if not obj:
            raise TrajectoryError("empty_argument", f"{traj.source}: high_pddl[{i}] {verb} has an empty argument that cannot be inferred")
        if verb == "PickupObject":
            held = obj
        elif verb == "PutObject":
            held = None
        actions.append(f"{ALFRED_VERBS[verb]} {obj}")
    if not actions:
        raise TrajectoryError("empty_plan", f"{traj.source}: no actions before NoOp")
    return actions


def choose_annotations(traj: Trajectory, mode: str, seed: int) -> List[Tuple[int, dict]]:
    """Which turk annotation(s) give the instruction: the first, all, or one chosen by a stable hash."""
    anns = [a for a in traj.anns if isinstance(a, dict) and str(a.get("task_desc", "")).strip()]
    if not anns:
        return []
    if mode == "all":
        return list(enumerate(anns))
    if mode == "seeded":
        h = int(hashlib.sha256(f"{seed}:{traj.uid}".encode()).hexdigest(), 16)
        i = h % len(anns)
        return [(i, anns[i])]
    return [(0, anns[0])]


def check_in_space(actions: List[str], space: ActionSpace, report: ConversionReport, traj: Trajectory) -> None:
    missing = [a for a in actions if a not in space]
    if missing:
        for a in missing:
            report.unmapped[a] += 1
        raise TrajectoryError("unmapped_action", f"{traj.source}: actions not in the {space.name} space: {missing}")


def step_image(traj: Trajectory, step: int, images_root: Optional[str]) -> Optional[str]:
    """The first frame of high-level step `step`, when the original tree's frames are at hand."""
    if not images_root or not traj.images:
        return None
    for im in traj.images:
        if im.get("high_idx") == step:
            path = os.path.join(images_root, traj.split, traj.task_dir, traj.trial, "raw_images", im["image_name"].replace(".png", ".jpg"))
            return path if os.path.exists(path) else os.path.join(images_root, traj.split, traj.task_dir, traj.trial, "raw_images", im["image_name"])
    return None

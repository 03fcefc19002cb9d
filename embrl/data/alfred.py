"""Reading ALFRED expert trajectories (original tree or compact JSON lines) and decomposing them
per step into (instruction, history a_0..a_{n-1}, label a_n..a_k) in the 225-action RFT vocabulary.

A row is read within limits, so that one hostile row cannot exhaust memory (the per-step decomposition holds a
plan's steps squared): at most MAX_ROW_BYTES bytes (a JSON line, or one traj_data.json), MAX_PLAN_STEPS high-level
steps, MAX_ANNOTATIONS annotations and MAX_OBJECT_COUNT instances of an object type. ALFRED's own largest are
about 10 KB, 20 steps, 6 annotations and 7 instances. A row over a limit is reported and skipped like any bad row."""

from __future__ import annotations

import glob
import hashlib
import json
import os
import re
from collections import Counter
from dataclasses import dataclass, field
from typing import Iterator, List, Optional, Tuple

from embrl.actions import ALFRED_VERBS, ActionSpace
from embrl.safe_io import atomic_open, printable, safe_join, warn

INFER_FROM_HELD = ("CleanObject", "HeatObject", "CoolObject")
TASK_TYPES = ("pick_and_place_simple", "pick_clean_then_place_in_recep", "pick_heat_then_place_in_recep",
              "pick_cool_then_place_in_recep", "pick_and_place_with_movable_recep", "pick_two_obj_and_place",
              "look_at_obj_in_light")
MAX_ROW_BYTES = 8 * 1024 * 1024
MAX_PLAN_STEPS = 1000
MAX_ANNOTATIONS = 20
MAX_OBJECT_COUNT = 100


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
    bad_rows: int = 0  # rows that could not be read at all (of the errors above)
    skipped: Counter = field(default_factory=Counter)  # reason -> trajectories skipped
    inferred: int = 0  # empty arguments filled in from the held object
    unmapped: Counter = field(default_factory=Counter)  # action names outside the action space


_TYPES = {"task_type": str, "task_dir": str, "trial": str, "task_id": str, "split": str, "high_pddl": list, "anns": list,
          "scene": dict, "pddl_params": dict, "plan": dict, "turk_annotations": dict, "images": list}


def warn_errors(errors: List[str], listed_in: str, shown: int = 20) -> None:
    """The first reported rows as warnings on stderr (stdout carries the command's JSON), escaped."""
    for err in errors[:shown]:
        warn(err)
    if len(errors) > shown:
        warn(f"{len(errors) - shown} more reported rows are listed in {listed_in}")


def _check_types(rec: dict, where: str = "") -> None:
    for key, typ in _TYPES.items():
        if key in rec and not isinstance(rec[key], typ):
            raise TypeError(f"field '{where}{key}' must be a {_TYPE_NAMES[typ]}, got {_json_type(rec[key])}")


_TYPE_NAMES = {str: "string", list: "list", dict: "JSON object"}


def _json_type(value) -> str:
    return {str: "a string", list: "a list", dict: "a JSON object", bool: "a boolean", int: "a number", float: "a number",
            type(None): "null"}.get(type(value), type(value).__name__)


def _check_items(rec: dict) -> None:
    """The nested shapes the environment builder reads, so a wrong type is named here rather than failing there."""
    for key in ("high_pddl", "anns"):
        if not all(isinstance(x, dict) for x in rec.get(key, [])):
            raise TypeError(f"field '{key}' must be a list of JSON objects")
    scene = rec.get("scene", {})
    objects = scene.get("objects", {}) if isinstance(scene, dict) else {}
    if objects is not None and (not isinstance(objects, dict) or not all(
            isinstance(v, int) and not isinstance(v, bool) for v in objects.values())):
        raise TypeError("field 'scene.objects' must map object types to counts")
    if objects and max(objects.values()) > MAX_OBJECT_COUNT:
        raise ValueError(f"field 'scene.objects' asks for more than {MAX_OBJECT_COUNT} instances of a type")
    toggles = scene.get("object_toggles", []) or []
    if not isinstance(toggles, list) or not all(isinstance(t, dict) for t in toggles):
        raise TypeError("field 'scene.object_toggles' must be a list of JSON objects")
    num = scene.get("scene_num")
    if num is not None and (not isinstance(num, int) or isinstance(num, bool)):
        raise TypeError("field 'scene.scene_num' must be an integer")
    if not all(isinstance(v, (str, bool, int)) for v in rec.get("pddl_params", {}).values()):
        raise TypeError("field 'pddl_params' must map names to strings, numbers or booleans")


def _check_anns(anns: list, key: str) -> None:
    for i, a in enumerate(anns):
        if not isinstance(a.get("task_desc", ""), str):
            raise TypeError(f"field '{key}[{i}].task_desc' must be a string, got {_json_type(a['task_desc'])}")
        descs = a.get("high_descs", [])
        if not isinstance(descs, list) or not all(isinstance(d, str) for d in descs):
            raise TypeError(f"field '{key}[{i}].high_descs' must be a list of strings")


def _check_size(high: list, anns: list) -> None:
    if len(high) > MAX_PLAN_STEPS:
        raise ValueError(f"the plan has {len(high)} high-level steps, more than the {MAX_PLAN_STEPS} a row may hold")
    if len(anns) > MAX_ANNOTATIONS:
        raise ValueError(f"the row has {len(anns)} annotations, more than the {MAX_ANNOTATIONS} it may hold")


def _check_task_type(task_type: str) -> None:
    if task_type not in TASK_TYPES:
        raise ValueError(f"unknown task type '{printable(task_type)}' (ALFRED's are {', '.join(TASK_TYPES)})")


def _climbs_out(name: str) -> bool:
    """safe_join's rule: an absolute path, a `..` part or a NUL would leave the root it is joined to."""
    return os.path.isabs(name) or ".." in re.split(r"[\\/]", name) or "\x00" in name


def _check_images(images: Optional[list], trial: str) -> None:
    """The original tree's frames are read from <images_root>/<split>/<task_dir>/<trial>/raw_images/<image_name>:
    a trial or image name that is absolute or holds `..` would read outside images_root."""
    for i, im in enumerate(images or []):
        if not isinstance(im, dict) or not isinstance(im.get("image_name"), str) or not isinstance(im.get("high_idx"), int) \
                or isinstance(im.get("high_idx"), bool):
            raise TypeError(f"field 'images[{i}]' must be a JSON object with a string 'image_name' and an integer 'high_idx'")
        if not im["image_name"] or _climbs_out(im["image_name"]):
            raise ValueError(f"field 'images[{i}].image_name' '{printable(im['image_name'])}' must be a file name under "
                             "raw_images (not absolute, no '..')")
    if images and _climbs_out(trial):
        raise ValueError(f"field 'task_id' '{printable(trial)}' names the trial's directory: it must be a relative name "
                         "(not absolute, no '..')")


def _from_record(rec: dict, source: str) -> Trajectory:
    """Either the compact extract's row or an original traj_data.json."""
    _check_types(rec)
    _check_items(rec)
    if "task_type" in rec:
        _check_task_type(rec["task_type"])
    if "plan" in rec:  # original ALFRED layout
        _check_types(rec["plan"], "plan.")
        _check_types(rec.get("turk_annotations", {}), "turk_annotations.")
        high = rec["plan"]["high_pddl"]
        if not all(isinstance(a, dict) for a in high):
            raise TypeError("field 'plan.high_pddl' must be a list of JSON objects")
        if not all(isinstance(a, dict) for a in rec.get("turk_annotations", {}).get("anns", [])):
            raise TypeError("field 'turk_annotations.anns' must be a list of JSON objects")
        anns = [{"task_desc": a.get("task_desc", ""), "high_descs": a.get("high_descs", [])} for a in rec.get("turk_annotations", {}).get("anns", [])]
        _check_anns(anns, "turk_annotations.anns")
        _check_size(high, anns)
        scene = rec.get("scene", {})
        parts = os.path.abspath(source).split(os.sep)  # absolute: a relative --src cannot make a part '..'
        task_dir = parts[-3] if len(parts) >= 3 else ""
        trial = rec.get("task_id", parts[-2] if len(parts) >= 2 else "")
        _check_images(rec.get("images"), trial)
        return Trajectory(task_dir, trial, rec["task_type"], rec.get("pddl_params", {}),
                          anns, high, {"floor_plan": scene.get("floor_plan"), "scene_num": scene.get("scene_num"), "objects": {}},
                          split=parts[-4] if len(parts) >= 4 else "", images=rec.get("images"), source=source)
    for key in ("task_type", "high_pddl", "anns"):
        if key not in rec:
            raise KeyError(key)
    _check_anns(rec["anns"], "anns")
    _check_size(rec["high_pddl"], rec["anns"])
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
                with open(p, "rb") as f:
                    raw = f.read(MAX_ROW_BYTES + 1)
                if len(raw) > MAX_ROW_BYTES:
                    raise ValueError(f"the file is longer than {MAX_ROW_BYTES} bytes")
                traj = _from_record(_parse_object(raw.decode("utf-8")), p)
            except (ValueError, KeyError, TypeError, RecursionError) as e:
                report.errors.append(f"{p}: {_describe(e)}")
                report.bad_rows += 1
                continue
            yield traj
        return
    if not os.path.isfile(src):
        raise FileNotFoundError(f"ALFRED source not found: {src}")
    with open(src, "rb") as f:  # bytes: one line that is not UTF-8 is reported, not fatal
        for lineno, raw in _bounded_lines(f, MAX_ROW_BYTES):
            if raw is not None and not raw.strip():
                continue
            where = f"{src}:{lineno}"
            try:
                if raw is None:
                    raise ValueError(f"the line is longer than {MAX_ROW_BYTES} bytes")
                traj = _from_record(_parse_object(raw.decode("utf-8")), where)
            except (ValueError, KeyError, TypeError, RecursionError) as e:
                report.errors.append(f"{where}: {_describe(e)}")
                report.bad_rows += 1
                continue
            yield traj


def _bounded_lines(f, limit: int) -> Iterator[Tuple[int, Optional[bytes]]]:
    """(line number, line) for each line of a binary file; None for a line over `limit` bytes, which is read past in
    chunks and never held whole."""
    lineno = 0
    while True:
        raw = f.readline(limit + 1)
        if not raw:
            return
        lineno += 1
        if len(raw) > limit and not raw.endswith(b"\n"):
            rest = raw
            while rest and not rest.endswith(b"\n"):
                rest = f.readline(1 << 20)
            yield lineno, None
        else:
            yield lineno, raw


def _parse_object(text: str) -> dict:
    rec = json.loads(text)
    if not isinstance(rec, dict):
        raise TypeError(f"row is not a JSON object (it is {_json_type(rec)})")
    try:
        json.dumps(rec, ensure_ascii=False).encode("utf-8")
    except UnicodeEncodeError as e:
        raise ValueError("a string holds a lone surrogate escape (e.g. \\ud800), which is not text") from e
    return rec


def _describe(e: Exception) -> str:
    if isinstance(e, KeyError):
        return f"missing field '{e.args[0]}'"
    if isinstance(e, RecursionError):
        return "JSON nested too deeply"
    if isinstance(e, UnicodeDecodeError):
        return f"not UTF-8 (byte 0x{e.object[e.start]:02x} at offset {e.start})"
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
            args = step["discrete_action"].get("args", [])
        except (KeyError, TypeError, AttributeError) as e:
            raise TrajectoryError("malformed_step", f"{traj.source}: high_pddl[{i}] has no discrete_action.action") from e
        if not isinstance(verb, str) or not isinstance(args, list) or not all(isinstance(a, str) for a in args):
            raise TrajectoryError("malformed_step", f"{traj.source}: high_pddl[{i}].discrete_action needs a string 'action' "
                                                    "and a list of strings 'args'")
        if verb == "NoOp":
            break
        if verb not in ALFRED_VERBS:
            raise TrajectoryError("unknown_verb", f"{traj.source}: high_pddl[{i}] has unknown verb '{printable(verb)}'")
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


def count_unmapped(actions: List[str], space: ActionSpace, report: ConversionReport) -> List[str]:
    """Records (and returns) the actions outside `space`. The trajectory is kept: the action map constrains what
    the model may output, not the expert's labels, and the paper's 43,898 samples include such steps as text."""
    missing = [a for a in actions if a not in space]
    for a in missing:
        report.unmapped[a] += 1
    return missing


def step_image(traj: Trajectory, step: int, images_root: Optional[str]) -> Optional[str]:
    """The first frame of high-level step `step`, when the original tree's frames are at hand."""
    if not images_root or not traj.images:
        return None
    for im in traj.images:
        if im.get("high_idx") == step:
            # read_trajectories refused rows whose names climb out; safe_join checks again, the split and task dir too
            parts = [p for p in (traj.split, traj.task_dir, traj.trial) if p] + ["raw_images"]
            frames = safe_join(images_root, *parts, what=f"{traj.source}: frame directory")
            name = im["image_name"]
            path = safe_join(frames, name.replace(".png", ".jpg"), what=f"{traj.source}: field 'images[].image_name'")
            return path if os.path.exists(path) else safe_join(frames, name, what=f"{traj.source}: field 'images[].image_name'")
    return None


def save_image(image, path: str) -> None:
    """A rendered observation, written to a new file beside `path` and renamed onto it: never through a link planted
    at `path`, never left half-written. Not fsynced one by one (that doubled a build's time): the builders write
    into a staged directory that replaces their output whole, and an image is never reused because it exists."""
    with atomic_open(path, "wb", fsync=False) as f:
        image.save(f, format="PNG")

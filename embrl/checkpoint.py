"""Checkpoint directories: written under a temporary name and renamed when complete, so a crash mid-save never
leaves a broken newest checkpoint; `resume=auto` takes the newest complete one."""

from __future__ import annotations

import json
import os
import re
import shutil
from typing import Any, Dict, Optional

COMPLETE = "COMPLETE"
_STEP_DIR = re.compile(r"^step_(\d+)$")


def tmp_dir(root: str, step: int) -> str:
    path = os.path.join(root, f".tmp_step_{step:06d}")
    shutil.rmtree(path, ignore_errors=True)
    os.makedirs(path)
    return path


def finalize(tmp: str, root: str, step: int, meta: Dict[str, Any]) -> str:
    with open(os.path.join(tmp, COMPLETE), "w") as f:
        json.dump(meta, f)
    final = os.path.join(root, f"step_{step:06d}")
    if os.path.exists(final):
        shutil.rmtree(final)
    os.replace(tmp, final)
    return final


def list_complete(root: str):
    if not os.path.isdir(root):
        return []
    out = []
    for name in os.listdir(root):
        m = _STEP_DIR.match(name)
        if m and os.path.isfile(os.path.join(root, name, COMPLETE)):
            out.append((int(m.group(1)), os.path.join(root, name)))
    return sorted(out)


def latest_checkpoint(root: str) -> Optional[str]:
    done = list_complete(root)
    return done[-1][1] if done else None


def resolve_resume(resume: Optional[str], root: str, key: str = "checkpoint.resume") -> Optional[str]:
    if not resume:
        return None
    if resume == "auto":
        return latest_checkpoint(root)
    if not os.path.isfile(os.path.join(resume, COMPLETE)):
        raise FileNotFoundError(f"'{key}' {resume} is not a complete embrl checkpoint (no {COMPLETE} marker)")
    return resume


def prune(root: str, keep: int) -> None:
    done = list_complete(root)
    for _, path in done[:-keep] if keep > 0 else []:
        shutil.rmtree(path, ignore_errors=True)

"""Checkpoint directories: written under a temporary name, fsynced, and renamed in when complete, so a crash
mid-save never leaves a broken newest checkpoint; `resume=auto` takes the newest complete one."""

from __future__ import annotations

import json
import os
import re
import shutil
from typing import Any, Dict, Optional

COMPLETE = "COMPLETE"
_STEP_DIR = re.compile(r"^step_(\d+)$")
_OLD_DIR = re.compile(r"^\.old_step_(\d+)$")


def tmp_dir(root: str, step: int) -> str:
    path = os.path.join(root, f".tmp_step_{step:06d}")
    shutil.rmtree(path, ignore_errors=True)
    os.makedirs(path)
    return path


def _fsync_path(path: str) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_tree(path: str) -> None:
    """Every file and directory under `path` reaches the disk before the rename that makes it visible."""
    for d, _, files in os.walk(path):
        for name in files:
            _fsync_path(os.path.join(d, name))
        _fsync_path(d)


def finalize(tmp: str, root: str, step: int, meta: Dict[str, Any]) -> str:
    """An existing checkpoint of the same step is moved aside, not deleted, until the new one is in place: a crash
    between the two renames leaves `.old_step_N`, which `list_complete` puts back."""
    with open(os.path.join(tmp, COMPLETE), "w") as f:
        json.dump(meta, f)
    fsync_tree(tmp)
    final = os.path.join(root, f"step_{step:06d}")
    old = os.path.join(root, f".old_step_{step:06d}")
    shutil.rmtree(old, ignore_errors=True)
    if os.path.exists(final):
        os.replace(final, old)
    os.replace(tmp, final)
    _fsync_path(root)
    shutil.rmtree(old, ignore_errors=True)
    return final


def _recover(root: str) -> None:
    for name in os.listdir(root):
        m = _OLD_DIR.match(name)
        if not m:
            continue
        final = os.path.join(root, f"step_{int(m.group(1)):06d}")
        old = os.path.join(root, name)
        if os.path.isfile(os.path.join(final, COMPLETE)):
            shutil.rmtree(old, ignore_errors=True)  # the new one made it: the old copy was left by a crash
        elif os.path.isfile(os.path.join(old, COMPLETE)):
            shutil.rmtree(final, ignore_errors=True)
            os.replace(old, final)


def list_complete(root: str):
    if not os.path.isdir(root):
        return []
    _recover(root)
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

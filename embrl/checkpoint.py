"""Checkpoint directories: written under a temporary name, fsynced, and renamed in when complete, so a crash
mid-save never leaves a broken newest checkpoint; `resume=auto` takes the newest complete one. The COMPLETE marker
records every file's size, so a checkpoint damaged after it was written (a truncated copy, a full disk during a
sync) is recognised before anything loads it: `resume=auto` then falls back to the previous intact one, with a
warning naming the damaged path."""

from __future__ import annotations

import json
import os
import re
import shutil
import zipfile
from typing import Any, Callable, Dict, Optional

from embrl.errors import RunError
from embrl.safe_io import fsync_path

COMPLETE = "COMPLETE"
_STEP_DIR = re.compile(r"^step_(\d+)$")
_OLD_DIR = re.compile(r"^\.old_step_(\d+)$")


def tmp_dir(root: str, step: int) -> str:
    path = os.path.join(root, f".tmp_step_{step:06d}")
    shutil.rmtree(path, ignore_errors=True)
    os.makedirs(path)
    return path


def fsync_tree(path: str) -> None:
    """Every file and directory under `path` reaches the disk before the rename that makes it visible."""
    for d, _, files in os.walk(path):
        for name in files:
            fsync_path(os.path.join(d, name))
        fsync_path(d)


def finalize(tmp: str, root: str, step: int, meta: Dict[str, Any]) -> str:
    """An existing checkpoint of the same step is moved aside, not deleted, until the new one is in place: a crash
    between the two renames leaves `.old_step_N`, which `list_complete` puts back."""
    meta = dict(meta, files=_sizes(tmp))
    with open(os.path.join(tmp, COMPLETE), "w") as f:
        json.dump(meta, f)
    fsync_tree(tmp)
    final = os.path.join(root, f"step_{step:06d}")
    old = os.path.join(root, f".old_step_{step:06d}")
    shutil.rmtree(old, ignore_errors=True)
    if os.path.exists(final):
        os.replace(final, old)
    os.replace(tmp, final)
    fsync_path(root)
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


def _sizes(path: str) -> Dict[str, int]:
    out = {}
    for d, _, files in os.walk(path):
        for name in files:
            full = os.path.join(d, name)
            out[os.path.relpath(full, path)] = os.path.getsize(full)
    return out


def damage(path: str) -> Optional[str]:
    """Why the checkpoint at `path` cannot be loaded (a file missing, truncated or unreadable), or None. Cheap: sizes
    against the marker's record, JSON parsed, torch files' zip directories read; no tensor is loaded."""
    try:
        with open(os.path.join(path, COMPLETE)) as f:
            meta = json.load(f)
        if not isinstance(meta, dict):
            return f"{COMPLETE} is not a JSON object"
        for rel, size in (meta.get("files") or {}).items():
            full = os.path.join(path, rel)
            if not os.path.isfile(full):
                return f"{rel} is missing"
            if os.path.getsize(full) != size:
                return f"{rel} has {os.path.getsize(full)} bytes, {size} when it was written"
        for d, _, files in os.walk(path):
            for name in files:
                full = os.path.join(d, name)
                if name.endswith(".json"):
                    with open(full) as f:
                        json.load(f)
                elif name.endswith(".pt") and not zipfile.is_zipfile(full):
                    return f"{os.path.relpath(full, path)} is not a readable torch file"
    except (OSError, ValueError) as e:  # json.JSONDecodeError and UnicodeDecodeError are ValueErrors
        return f"{type(e).__name__}: {e}"
    return None


def latest_checkpoint(root: str, warn: Optional[Callable[[str], None]] = None) -> Optional[str]:
    """The newest complete, undamaged checkpoint under `root`; each damaged newer one is passed over with a warning."""
    done = list_complete(root)
    for _, path in reversed(done):
        why = damage(path)
        if why is None:
            return path
        if warn:
            warn(f"checkpoint {path} is damaged ({why}); trying the one before it")
    if done:
        raise RunError(f"every checkpoint under {root} is damaged ({len(done)} found); resume from none "
                       f"(checkpoint.resume=null) into another output directory, or repair one")
    return None


def resolve_resume(resume: Optional[str], root: str, key: str = "checkpoint.resume",
                   warn: Optional[Callable[[str], None]] = None) -> Optional[str]:
    if not resume:
        return None
    if resume == "auto":
        return latest_checkpoint(root, warn)
    if not os.path.isfile(os.path.join(resume, COMPLETE)):
        raise FileNotFoundError(f"'{key}' {resume} is not a complete embrl checkpoint (no {COMPLETE} marker)")
    why = damage(resume)
    if why:
        raise RunError(f"'{key}' {resume} is damaged: {why}")
    return resume


def prune(root: str, keep: int) -> None:
    done = list_complete(root)
    for _, path in done[:-keep] if keep > 0 else []:
        shutil.rmtree(path, ignore_errors=True)

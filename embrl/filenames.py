"""File names made from input fields (trial ids, subset names): they must stay inside the output directory."""

from __future__ import annotations

import hashlib
import os
import re

_UNSAFE = re.compile(r"[^A-Za-z0-9_.-]")
MAX_LEN = 120


def safe_filename(value: object) -> str:
    """`value` as one path component: separators and other unsafe characters become '_' and a leading dot is
    replaced, so "/abs/x" or "../../x" cannot leave the directory. A changed name gets a hash of the original,
    so two inputs that differ only in unsafe characters still get two files."""
    text = str(value)
    name = _UNSAFE.sub("_", text)
    if name.startswith("."):
        name = "_" + name[1:]
    if name == text and 0 < len(name) <= MAX_LEN:
        return name
    digest = hashlib.sha256(text.encode("utf-8", "surrogatepass")).hexdigest()[:10]
    return f"{name[:MAX_LEN]}-{digest}"


def under(path: str, root: str) -> bool:
    """Whether path is root or inside it, links resolved."""
    p, r = os.path.realpath(path), os.path.realpath(root)
    return p == r or p.startswith(r.rstrip(os.sep) + os.sep)

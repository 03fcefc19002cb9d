"""LLaMA-Factory "sharegpt" rows (`messages`, `images`, one `<image>` marker per image) -> training examples with
labels on assistant tokens only."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, List, Optional, Tuple

from embrl.errors import InputError
from embrl.models.processor import VISION_TOKENS, VLProcessor, chat_text, tokenizer_of
from embrl.safe_io import read_json, safe_join

IMAGE_MARKER = "<image>"
IGNORE = -100


@dataclass
class SFTExample:
    input_ids: List[int]
    labels: List[int]  # IGNORE outside assistant turns
    images: List[str]
    source: str


ROLES = ("system", "user", "assistant")


def label_tokens(examples) -> int:
    """The tokens SFT's loss reads: labels past the first position (each is predicted from the one before)."""
    return sum(sum(1 for x in ex.labels[1:] if x != IGNORE) for ex in examples)


def _json_type(value: Any) -> str:
    return {str: "a string", list: "a list", dict: "a JSON object", bool: "a boolean", int: "a number", float: "a number",
            type(None): "null"}.get(type(value), type(value).__name__)


def _load_rows(path: str) -> Tuple[List[Tuple[int, Any]], List[Tuple[int, str]]]:
    """(line or item number, parsed row) and the lines that are not JSON; a .jsonl file is decoded line by line,
    so one line that is not UTF-8 is reported, not fatal."""
    if path.endswith(".json"):
        data = read_json(path, what="a JSON list of sharegpt rows")
        if not isinstance(data, list):
            raise InputError(f"{path}: must hold a JSON list of sharegpt rows, it holds {_json_type(data)}")
        return list(enumerate(data, 1)), []
    numbered, errors = [], []
    with open(path, "rb") as f:
        for i, line in enumerate(f, 1):
            if line.strip():
                try:
                    numbered.append((i, json.loads(line.decode("utf-8"))))
                except (ValueError, RecursionError) as e:
                    errors.append((i, f"{path}:{i}: not JSON ({e})"))
    return numbered, errors


def _row_problem(row: Any, base: str) -> Tuple[Optional[str], List[str]]:
    """What makes a row unusable (None when nothing does), and its image paths joined to the dataset's folder."""
    if not isinstance(row, dict):
        return f"row is not a JSON object (it is {_json_type(row)})", []
    msgs = row.get("messages")
    if not isinstance(msgs, list) or not msgs:
        return "missing field 'messages'", []
    for k, m in enumerate(msgs):
        if not isinstance(m, dict):
            return f"messages[{k}] is not a JSON object (it is {_json_type(m)})", []
        if "role" not in m:
            return f"messages[{k}] has no 'role'", []
        if m["role"] not in ROLES:  # an int or a bool is refused here too
            return f"messages[{k}].role must be one of {', '.join(ROLES)}, got {m['role']!r}", []
        if not isinstance(m.get("content"), str):
            return f"messages[{k}].content must be a string, got {_json_type(m.get('content'))}", []
    names = row.get("images", [])
    if not isinstance(names, list) or not all(isinstance(im, str) for im in names):
        return "field 'images' must be a list of strings (paths relative to the dataset)", []
    markers = sum(m["content"].count(IMAGE_MARKER) for m in msgs)
    if markers != len(names):
        return f"{markers} '<image>' markers but {len(names)} images", []
    images = []
    for j, im in enumerate(names):
        try:
            images.append(safe_join(base, im, what=f"images[{j}]"))  # a row names files of its dataset, nothing else
        except InputError as e:
            return str(e), []
        if not os.path.isfile(images[-1]):
            return f"images[{j}] {im} not found under {base}", []
    roles = {m["role"] for m in msgs}
    if "user" not in roles:
        return "no user turn", []
    if "assistant" not in roles:
        return "no assistant turn", []
    return None, images


def read_sharegpt(path: str) -> Tuple[List[dict], List[str]]:
    """A .json list, a .jsonl file, or a directory holding sft.jsonl; bad rows are reported by line, the rest kept."""
    if os.path.isdir(path):
        path = os.path.join(path, "sft.jsonl")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"SFT data not found: {path} (build it with `embrl data sft-expert`)")
    numbered, unparsed = _load_rows(path)
    base = os.path.dirname(os.path.abspath(path))
    rows, errors = [], list(unparsed)
    for i, row in numbered:
        problem, images = _row_problem(row, base)
        if problem:
            errors.append((i, f"{path}:{i}: {problem}"))
            continue
        extra = {k: v for k, v in row.items() if k not in ("messages", "images")}
        rows.append({**extra, "messages": row["messages"], "images": images, "source": f"{path}:{i}"})
    return rows, [e for _, e in sorted(errors)]


def to_chat(messages: List[dict]) -> List[dict]:
    """`<image>` markers -> image parts of the chat template."""
    out = []
    for m in messages:
        text = str(m.get("content", ""))
        if IMAGE_MARKER in text:
            parts = []
            for j, piece in enumerate(text.split(IMAGE_MARKER)):
                if j > 0:
                    parts.append({"type": "image", "image": "<image>"})
                if piece:
                    parts.append({"type": "text", "text": piece})
            out.append({"role": m["role"], "content": parts})
        else:
            out.append({"role": m["role"], "content": text})
    return out


def _segments(proc, chat: List[dict]) -> List[Tuple[str, bool]]:
    """The conversation's text cut into (piece, is_assistant_output) in order."""
    segs, done = [], ""
    for k, m in enumerate(chat):
        if m["role"] != "assistant":
            continue
        prefix = chat_text(proc, chat[:k], add_generation_prompt=True)
        full = chat_text(proc, chat[: k + 1], add_generation_prompt=False)
        if not (prefix.startswith(done) and full.startswith(prefix)):
            raise ValueError("the chat template does not render turns incrementally")
        segs += [(prefix[len(done):], False), (full[len(prefix):], True)]
        done = full
    return segs


@lru_cache(maxsize=4)
def _special_tokens(tok: Any) -> Tuple[str, ...]:
    """The tokenizer's control tokens (`<|im_start|>`, `<|image_pad|>`, ...): written in a row's text they would be
    tokenized as the tokens themselves, forging turns or image slots."""
    added = getattr(tok, "added_tokens_decoder", {}) or {}
    names = {t.content for t in added.values() if getattr(t, "special", False)}
    names.update(getattr(tok, "all_special_tokens", []) or [])
    names.update(t for t in VISION_TOKENS if t in tok.get_vocab())
    return tuple(sorted(names))


def refused_token(row: dict, tok: Any) -> Optional[str]:
    """`file:line: messages[k] holds ...` for the first literal special token in the row's text, else None."""
    specials = _special_tokens(tok)
    for k, m in enumerate(row["messages"]):
        found = [(m["content"].find(t), t) for t in specials if t in m["content"]]
        if found:
            hit = min(found)[1]  # the first in the text: what the user will look for
            return (f"{row['source']}: messages[{k}] ({m['role']}) holds the literal special token {hit!r}; such rows are "
                    f"refused (write images as '{IMAGE_MARKER}' and leave the chat markup to the template)")
    return None


def _open_images(row: dict) -> list:
    from PIL import Image

    out = []
    for path in row["images"]:
        try:
            with Image.open(path) as im:
                out.append(im.convert("RGB"))
        except Exception as e:  # PIL's decoders raise OSError, SyntaxError, struct.error...: the file is not a usable image
            raise InputError(f"{row['source']}: image {path} cannot be read ({e})") from None
    return out


def encode_row(row: dict, proc: Any, cutoff_len: int, overlong: str) -> Optional[SFTExample]:
    """Labels cover the assistant turns (their content and end marker); None when dropped for length. A row that
    cannot be used (an image that does not open, a literal special token in its text) raises InputError naming it."""
    from embrl.models.processor import IMAGE_PAD

    tok = tokenizer_of(proc)
    if row["images"] and not isinstance(proc, VLProcessor):
        raise InputError(f"{row['source']}: images need a VL model's processor")
    refused = refused_token(row, tok)
    if refused:
        raise InputError(refused)
    grid = proc.images(_open_images(row))[1] if row["images"] else None
    ids: List[int] = []
    labels: List[int] = []
    used = 0
    for text, is_output in _segments(proc, to_chat(row["messages"])):
        n_img = text.count(IMAGE_PAD)
        if n_img:
            if grid is None:
                raise InputError(f"{row['source']}: images need a VL model's processor")
            text = proc.expand(text, grid[used: used + n_img])
            used += n_img
        piece = tok(text, add_special_tokens=False)["input_ids"]
        ids += piece
        labels += piece if is_output else [IGNORE] * len(piece)
    if len(ids) > cutoff_len:
        if overlong == "drop":
            return None
        ids, labels = ids[:cutoff_len], labels[:cutoff_len]
        if grid is not None:
            pad = tok.convert_tokens_to_ids(IMAGE_PAD)
            if ids.count(pad) != int(grid.prod(-1).sum()) // (proc.merge_size ** 2):
                return None  # truncation cut into the image: unusable
    if all(x == IGNORE for x in labels):
        return None
    return SFTExample(ids, labels, row["images"], row["source"])

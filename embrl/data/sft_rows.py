"""LLaMA-Factory "sharegpt" rows (`messages`, `images`, one `<image>` marker per image) -> training examples with
labels on assistant tokens only."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from typing import Any, List, Optional, Tuple

from embrl.models.processor import VLProcessor, chat_text, tokenizer_of

IMAGE_MARKER = "<image>"
IGNORE = -100


@dataclass
class SFTExample:
    input_ids: List[int]
    labels: List[int]  # IGNORE outside assistant turns
    images: List[str]
    source: str


def read_sharegpt(path: str) -> Tuple[List[dict], List[str]]:
    """A .json list, a .jsonl file, or a directory holding sft.jsonl; bad rows are reported by line."""
    if os.path.isdir(path):
        path = os.path.join(path, "sft.jsonl")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"SFT data not found: {path} (build it with `embrl data sft-expert`)")
    rows, errors = [], []
    if path.endswith(".json"):
        with open(path) as f:
            data = json.load(f)
        numbered = list(enumerate(data, 1))
    else:
        numbered = []
        with open(path) as f:
            for i, line in enumerate(f, 1):
                if line.strip():
                    try:
                        numbered.append((i, json.loads(line)))
                    except ValueError as e:
                        errors.append(f"{path}:{i}: not JSON ({e})")
    base = os.path.dirname(os.path.abspath(path))
    for i, row in numbered:
        msgs = row.get("messages") if isinstance(row, dict) else None
        if not isinstance(msgs, list) or not msgs:
            errors.append(f"{path}:{i}: missing field 'messages'")
            continue
        images = [im if os.path.isabs(im) else os.path.join(base, im) for im in row.get("images", [])]
        markers = sum(str(m.get("content", "")).count(IMAGE_MARKER) for m in msgs)
        if markers != len(images):
            errors.append(f"{path}:{i}: {markers} '<image>' markers but {len(images)} images")
            continue
        if not any(m.get("role") == "assistant" for m in msgs):
            errors.append(f"{path}:{i}: no assistant turn")
            continue
        extra = {k: v for k, v in row.items() if k not in ("messages", "images")}
        rows.append({**extra, "messages": msgs, "images": images, "source": f"{path}:{i}"})
    return rows, errors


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


def encode_row(row: dict, proc: Any, cutoff_len: int, overlong: str) -> Optional[SFTExample]:
    """Labels cover the assistant turns (their content and end marker); None when dropped for length."""
    from embrl.models.processor import IMAGE_PAD

    tok = tokenizer_of(proc)
    grid = proc.images(row["images"])[1] if (row["images"] and isinstance(proc, VLProcessor)) else None
    ids: List[int] = []
    labels: List[int] = []
    used = 0
    if row["images"] and not isinstance(proc, VLProcessor):
        raise ValueError(f"{row['source']}: images need a VL model's processor")
    for text, is_output in _segments(proc, to_chat(row["messages"])):
        n_img = text.count(IMAGE_PAD)
        if n_img:
            if grid is None:
                raise ValueError(f"{row['source']}: images need a VL model's processor")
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

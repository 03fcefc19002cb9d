"""Turning a model's completion into a plan (docs/REWARD_SPEC.md, "Reading the completion").

Never raises: every failure becomes a reason code that the run's metrics count.
"""

from __future__ import annotations

import ast
import json
from dataclasses import dataclass
from typing import Any, List, Optional

ASSISTANT_HEADER = "<|im_start|>assistant\n"
END_MARKERS = ("<|im_end|>", "<|endoftext|>")
REQUIRED_KEYS = ("reasoning_and_reflection", "visual_state_description", "language_plan", "executable_plan")
FENCE = "```"


@dataclass
class ParsedResponse:
    obj: Optional[dict]  # the top-level JSON object, or None
    reason: str  # ok | empty | parse_error | not_object


def extract_text(response: str, strip_code_fence: bool = True) -> str:
    text = response if isinstance(response, str) else str(response)
    idx = text.rfind(ASSISTANT_HEADER)
    if idx >= 0:
        text = text[idx + len(ASSISTANT_HEADER):]
    for marker in END_MARKERS:
        text = text.replace(marker, "")
    text = text.strip()
    if strip_code_fence:
        text = unwrap_fence(text)
    return text


def unwrap_fence(text: str) -> str:
    """The body of the outermost fenced block: from the first fence (when it opens before any JSON object does) to
    the last one. A fence inside a JSON object (a string that mentions one) is part of the answer, not a wrapper.
    Plain string scans: a regex with lazy groups was cubic on an unclosed fence followed by white space."""
    start = text.find(FENCE)
    if start < 0:
        return text
    brace = text.find("{")
    if 0 <= brace < start:
        return text
    end = text.rfind(FENCE)
    if end <= start:
        return text  # no closing fence
    i = start + len(FENCE)
    while i < end and text[i] in " \t":
        i += 1
    if text[i:i + 4].lower() == "json":
        i += 4
    while i < end and text[i] in " \t":
        i += 1
    if i < end and text[i] == "\n":
        i += 1
    return text[i:end].strip()


def parse_response(response: str, strip_code_fence: bool = True) -> ParsedResponse:
    try:
        text = extract_text(response, strip_code_fence)
    except Exception:  # e.g. a str subclass with a broken __str__
        return ParsedResponse(None, "parse_error")
    if not text:
        return ParsedResponse(None, "empty")
    try:
        obj = json.loads(text)
    except (ValueError, RecursionError, MemoryError):
        return ParsedResponse(None, "parse_error")
    if not isinstance(obj, dict):
        return ParsedResponse(None, "not_object")
    return ParsedResponse(obj, "ok")


def is_int_id(value: Any) -> bool:
    """A JSON integer; JSON booleans are not ids (bool is an int subclass in Python)."""
    return isinstance(value, int) and not isinstance(value, bool)


def plan_items(obj: Optional[dict]) -> Optional[list]:
    """The executable plan as a list, or None when it is missing or not a list."""
    if obj is None:
        return None
    plan = obj.get("executable_plan")
    return plan if isinstance(plan, list) else None


def normalize_name(name: str) -> str:
    return name.strip().lower()


def parse_label(label: Any) -> List[str]:
    """Labels arrive as a list, a JSON list string, or the string form of a Python list."""
    if isinstance(label, (list, tuple)):
        items = list(label)
    elif isinstance(label, str):
        text = label.strip()
        if not text:
            return []
        try:
            items = json.loads(text)
        except RecursionError as e:
            raise ValueError("label is nested too deeply") from e
        except ValueError:
            try:
                items = ast.literal_eval(text)
            except (ValueError, SyntaxError, MemoryError, RecursionError) as e:
                raise ValueError(f"label is neither a JSON list nor a Python list literal: {text[:80]!r}") from e
        if not isinstance(items, (list, tuple)):
            raise ValueError(f"label must be a list of action names, got {type(items).__name__}")
    else:
        raise ValueError(f"label must be a list or a string, got {type(label).__name__}")
    if not all(isinstance(x, str) for x in items):
        raise ValueError("every label item must be an action name string")
    return list(items)

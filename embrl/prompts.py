"""Prompt templates in the substance of the paper's appendix F.2, with token-length accounting."""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Callable, List, Optional, Sequence, Set, Tuple

from embrl.actions import ActionSpace

TEMPLATES = os.path.join(os.path.dirname(__file__), "templates")


@lru_cache(maxsize=8)
def load_template(name: str) -> str:
    path = os.path.join(TEMPLATES, f"{name}.txt")
    if not os.path.isfile(path):
        raise ValueError(f"unknown prompt template '{name}' (rft | eb_alfred | eb_habitat)")
    with open(path) as f:
        return f.read()


def rft_prompt(instruction: str, history: Sequence[str], space: ActionSpace) -> str:
    """The RFT training prompt: instruction plus the action history a_0..a_{n-1}."""
    return load_template("rft").format(
        max_id=len(space) - 1,
        action_list=space.numbered(),
        instruction=instruction.strip(),
        history=", ".join(history),
    )


def format_feedback_history(steps: Sequence[dict]) -> str:
    """EmbodiedBench's interaction history: action id, name and the environment's feedback per step."""
    if not steps:
        return ""
    lines = ["## The action history:"]
    for i, s in enumerate(steps):
        lines.append(f"Step {i}, action id {s['action_id']}, {s['action_name']}, env feedback: {s['env_feedback']}")
    return "\n".join(lines) + "\n"


PROMPT_ACTIONS = ("all", "scene")


def scene_action_ids(space: ActionSpace, object_types: Set[str]) -> List[int]:
    """The ids of the actions a scene can make sense of: those naming an object type the scene holds (`find a
    Cabinet_2` names Cabinet) and those naming none (`put down the object in hand`). Ids are the space's own."""
    out = []
    for i, name in enumerate(space.actions):
        last = name.rsplit(" ", 1)[-1]
        obj = re.sub(r"_\d+$", "", last)
        if not obj[:1].isupper() or obj in object_types:
            out.append(i)
    return out


def prompt_action_ids(env: Any, mode: str) -> Optional[List[int]]:
    """`data.prompt_actions`: all (the paper's prompt, None) | scene (a CPU option: only the actions of the episode's
    own objects are listed, about a third of EB-ALFRED's ~170; ids unchanged)."""
    if mode == "all":
        return None
    if mode != "scene":
        raise ValueError(f"'data.prompt_actions' is '{mode}'; expected one of {', '.join(PROMPT_ACTIONS)}")
    scene = env._template  # the episode's scene as built, before any action moved things
    return scene_action_ids(env.action_space, {e.type for e in scene.entities.values()})


def eval_prompt(template: str, instruction: str, space: ActionSpace, history_steps: Sequence[dict] = (), examples: Sequence[str] = (),
                only_ids: Optional[Sequence[int]] = None, list_order: str = "id_first") -> str:
    """EB-ALFRED / EB-Habitat evaluation prompt (also the SFT prompt); `only_ids`: list just those actions;
    `list_order`: data.action_list_order."""
    ex = ""
    if examples:
        ex = "\n## Task Execution Example:\n" + "\n\n".join(examples) + "\n"
    return load_template(template).format(
        max_id=len(space) - 1,
        action_list=space.numbered(only_ids, list_order),
        examples=ex,
        instruction=instruction.strip(),
        history=format_feedback_history(history_steps),
    )


@dataclass
class LengthCheck:
    tokens: int
    kept: bool
    truncated: bool


def check_length(text: str, count_tokens: Optional[Callable[[str], int]], max_len: int, policy: str) -> Tuple[str, LengthCheck]:
    """Accounts a prompt against prompt_max_len: drop, truncate (keeps the head and the instruction tail) or error."""
    if count_tokens is None:
        return text, LengthCheck(-1, True, False)
    n = count_tokens(text)
    if n <= max_len:
        return text, LengthCheck(n, True, False)
    if policy == "error":
        raise ValueError(f"prompt has {n} tokens > data.prompt_max_len={max_len}")
    if policy == "drop":
        return text, LengthCheck(n, False, False)
    # truncate the middle (the action list) so the instruction and output rules at the end survive
    keep_tail = text[len(text) // 2:]
    head = text[: max(0, int(len(text) * max_len / n) - len(keep_tail))]
    out = head + keep_tail
    while count_tokens(out) > max_len and head:
        head = head[: int(len(head) * 0.9)]
        out = head + keep_tail
    return out, LengthCheck(count_tokens(out), True, True)


def user_message(text: str, image: Optional[str]) -> List[dict]:
    """OpenRLHF / MM-Eureka `message` layout: one user turn with an image (if any) and the text."""
    content: List[dict] = []
    if image is not None:
        content.append({"type": "image", "image": image})
    content.append({"type": "text", "text": text})
    return [{"role": "user", "content": content}]

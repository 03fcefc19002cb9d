"""Room to answer: whether the generation limits (`rollout.generate_max_len` for RFT samples, `eval.max_new_tokens`
for the evaluation's plans) hold the expert's own answers in the model's tokenizer. A plan cut at the limit is
unreadable, scores 0 and, at temperature, makes a group's spread noise: with SmolLM2's tokenizer 90 of 197 expert
plans were over 160 tokens, and the first RFT run starved on it. Checked on the expert-rendered SFT rows (a first
plan is the longest answer a trajectory asks for) before anything that generates starts."""

from __future__ import annotations

from typing import Dict, List, Sequence

from embrl.errors import ConfigError
from embrl.safe_io import printable, warn


def assistant_lengths(rows: Sequence[dict], tokenizer) -> List[int]:
    """Tokens of each row's last assistant turn (the plan the model must write), without special tokens. A row with
    no assistant turn, or whose messages are not JSON objects, is skipped with a warning naming it."""
    from embrl.models.processor import text_only_messages

    out = []
    for i, r in enumerate(rows, 1):
        msgs = r.get("messages") if isinstance(r, dict) else None
        turns = [m for m in msgs if isinstance(m, dict) and m.get("role") == "assistant"] if isinstance(msgs, list) else []
        if not turns or not all(isinstance(m, dict) for m in msgs):
            where = r.get("source", f"row {i}") if isinstance(r, dict) else f"row {i}"
            warn(f"{where}: skipped for the answer-length check: its 'messages' must be JSON objects with an assistant turn")
            continue
        answer = text_only_messages(turns[-1:])[0]
        out.append(len(tokenizer(str(answer.get("content", "")), add_special_tokens=False)["input_ids"]))
    return out


def length_summary(lengths: Sequence[int]) -> Dict[str, int]:
    s = sorted(lengths)
    return {"rows": len(s), "median": s[len(s) // 2], "p90": s[min(len(s) - 1, int(0.9 * len(s)))], "max": s[-1]} if s else {"rows": 0}


def check_room(lengths: Sequence[int], limits: Dict[str, int], where: str, max_cut: float) -> List[str]:
    """Raises ConfigError naming the key when a limit cuts more than `max_cut` (repro.max_cut_answers) of the answers;
    returns a warning line per limit that cuts some (escaped; the caller prints them, on stderr)."""
    if not lengths:
        return []
    summ = length_summary(lengths)
    warnings = []
    for key, limit in limits.items():
        cut = sum(1 for n in lengths if n > limit)
        if not cut:
            continue
        msg = printable(f"'{key}'={limit} cuts {cut} of {len(lengths)} expert answers in {where} (tokens: median {summ['median']}, "
                        f"p90 {summ['p90']}, max {summ['max']})")  # `where` names files: printed, and so escaped
        if cut > max_cut * len(lengths):
            raise ConfigError(msg + f"; a cut plan is unreadable and scores 0: raise '{key}' to at least {summ['p90']}"
                              f" (or 'repro.max_cut_answers' to allow it)")
        warnings.append("warning: " + msg)
    return warnings

"""Which rule each invalid action broke: the environment's feedback with the objects and the action written out
replaced by placeholders, counted over every executed step of the episodes (not only the last, as
`failure_cause` reports), so that `summary.json` says what a planner keeps getting wrong."""

from __future__ import annotations

import re
from collections import Counter
from functools import lru_cache
from typing import Any, Dict, Iterable, List

from embrl.actions import eb_alfred_objects
from embrl.safe_io import printable

_PREFIX = "Last action is invalid. "
_QUOTED = re.compile(r"'[^']*'")
_WORD = re.compile(r"\b([A-Za-z]+)(?:_\d+)?\b")


@lru_cache(maxsize=1)
def _objects() -> frozenset:
    return frozenset(name for names in eb_alfred_objects().values() for name in names)


def feedback_rule(feedback: str) -> str:
    """'Cannot find Cart: there is no Cart in the scene.' -> 'Cannot find X: there is no X in the scene.'"""
    text = feedback[len(_PREFIX):] if feedback.startswith(_PREFIX) else feedback
    text = _QUOTED.sub("'<action>'", text)
    objs = _objects()
    return _WORD.sub(lambda m: "X" if m.group(1) in objs else m.group(0), text).strip()


def invalid_action_rules(records: Iterable[Dict[str, Any]]) -> Dict[str, int]:
    """Rule -> count of invalid actions, most common first; planner calls without a readable plan are counted
    in `planner_output_errors`, not here."""
    counts: Counter = Counter()
    for rec in records:
        for step in rec.get("trajectory", []):
            if not step.get("success", True):
                counts[feedback_rule(step.get("env_feedback", ""))] += 1
    return dict(counts.most_common())


def rule_table(rules: Dict[str, int], top: int = 10) -> List[str]:
    total = sum(rules.values())
    lines = ["| invalid actions: rule broken | count | share |", "|---|---|---|"]
    for rule, n in list(rules.items())[:top]:
        lines.append(f"| {printable(rule)} | {n} | {n / total:.2f} |")  # feedback quotes the data's object names
    return lines

"""`embrl score`: score JSON-lines of {response, label[, group]} with the training rules."""

from __future__ import annotations

import contextlib
import json
import os
import sys
from collections import Counter, OrderedDict
from dataclasses import dataclass, field
from typing import Any, Dict, Iterable, List, Tuple

from embrl.advantage import group_advantages
from embrl.errors import InputError
from embrl.filter import filter_group
from embrl.reward import RewardRules, checked_reward_func, load_action_map, load_reward_file, score_response
from embrl.safe_io import atomic_open


@dataclass
class ScoreReport:
    rows: List[dict]
    errors: List[str]  # "<file>:<line>: <what>"
    reasons: Counter = field(default_factory=Counter)
    reward_errors: int = 0  # of `errors`: rows kept and scored 0 because the reward file gave no finite number
    groups_total: int = 0
    groups_kept: int = 0

    def summary(self) -> Dict[str, Any]:
        n = len(self.rows)
        mean = lambda key: (sum(r[key] for r in self.rows) / n) if n else 0.0  # noqa: E731
        out = {
            "samples": n,
            "bad_rows": len(self.errors) - self.reward_errors,
            "reward_mean": mean("reward"),
            "format_reward_mean": mean("format_reward"),
            "accuracy_reward_mean": mean("accuracy_reward"),
            "reasons": dict(self.reasons),
        }
        if self.groups_total:
            out["groups"] = self.groups_total
            out["groups_kept"] = self.groups_kept
            out["filter_pass_rate"] = self.groups_kept / self.groups_total
        if self.reward_errors:
            out["reward_errors"] = self.reward_errors
        return out


def read_rows(path: str) -> Tuple[List[Tuple[int, dict]], List[str]]:
    if os.path.isdir(path):
        raise InputError(f"--input {path} is a directory; give a JSON-lines file")
    rows, errors = [], []
    with open(path, "rb") as f:  # bytes: a line that is not UTF-8 is reported and skipped, not silently replaced
        for lineno, raw in enumerate(f, 1):
            if not raw.strip():
                continue
            try:
                line = raw.decode("utf-8")
            except UnicodeDecodeError as e:
                errors.append(f"{path}:{lineno}: not UTF-8 (byte 0x{raw[e.start]:02x} at offset {e.start})")
                continue
            try:
                row = json.loads(line, parse_constant=_no_constant)
            except ValueError as e:
                errors.append(f"{path}:{lineno}: not JSON ({getattr(e, 'msg', e)})")
                continue
            except RecursionError:
                errors.append(f"{path}:{lineno}: not JSON (nested too deeply)")
                continue
            if not isinstance(row, dict):
                errors.append(f"{path}:{lineno}: a row must be a JSON object")
                continue
            missing = [k for k in ("response", "label") if k not in row]
            if missing:
                errors.append(f"{path}:{lineno}: missing field {', '.join(repr(m) for m in missing)}")
                continue
            if not isinstance(row["response"], str):
                errors.append(f"{path}:{lineno}: field 'response' must be a string")
                continue
            rows.append((lineno, row))
    return rows, errors


def _no_constant(name: str):
    # Python's json reads NaN/Infinity, which is not JSON: such a row is refused here, not written back out
    raise ValueError(f"{name} is not valid JSON")


def score_rows(numbered: Iterable[Tuple[int, dict]], cfg: Any, source: str = "<input>") -> ScoreReport:
    """Scores rows (with the config's reward.* and filter.* keys), then groups, filters, advantages."""
    rules = RewardRules.from_config(cfg.reward)
    amap = load_action_map(cfg.reward.action_map)
    user_fn = _user_reward(cfg.reward.reward_file) if cfg.reward.reward_file else None
    report = ScoreReport(rows=[], errors=[])
    numbered = list(numbered)
    lines: List[int] = []  # each scored row's line
    for lineno, row in numbered:
        try:
            s = score_response(row["response"], row["label"], amap, rules)
        except ValueError as e:  # the label, never the response
            report.errors.append(f"{source}:{lineno}: field 'label': {e}")
            continue
        out = dict(row)
        out.update(format_reward=s.format_reward, accuracy_reward=s.accuracy_reward, reward=s.reward, reason=s.reason)
        report.reasons[s.reason] += 1
        report.rows.append(out)
        lines.append(lineno)
    if user_fn is not None and report.rows:
        try:
            with contextlib.redirect_stdout(sys.stderr):  # the user's prints must not mix into the summary JSON
                res, problems = checked_reward_func(user_fn, [r["response"] for r in report.rows], [r.get("prompt", "") for r in report.rows],
                                                    [r["label"] for r in report.rows])
        except (Exception, SystemExit) as e:  # the user's code: whatever it raises is reported with the file it came from
            raise InputError(f"'reward.reward_file' {cfg.reward.reward_file}: {type(e).__name__}: {e}") from e
        for i, r in enumerate(report.rows):
            r["reward"] = res["rewards"][i]
            if i in problems:  # kept, scored 0, and said so in the row and on stderr
                r["reward_error"] = problems[i]
                report.errors.append(f"{source}:{lines[i]}: 'reward.reward_file' {cfg.reward.reward_file}: {problems[i]}")
                report.reward_errors += 1
    groups: "OrderedDict[Any, List[dict]]" = OrderedDict()
    for r in report.rows:
        if "group" in r:
            groups.setdefault(json.dumps(r["group"], sort_keys=True), []).append(r)
    for members in groups.values():
        adv = group_advantages([m["reward"] for m in members], cfg.rft.advantage_estimator)
        d = filter_group([m["accuracy_reward"] for m in members], cfg.filter.metric, cfg.filter.lower, cfg.filter.upper, cfg.filter.enabled)
        report.groups_total += 1
        report.groups_kept += int(d.kept)
        for m, a in zip(members, adv):
            m.update(advantage=a, group_metric=d.metric, group_kept=d.kept)
    return report


def _user_reward(path: str):
    try:
        return load_reward_file(path)
    except Exception as e:  # a syntax error or an import failure in the user's file
        raise InputError(f"'reward.reward_file' {path} cannot be loaded: {type(e).__name__}: {e}") from e


# line breaks other than "\n" that str.splitlines() (and many JSONL readers) split on: escaped, so a row stays one line
_LINE_BREAKS = {"\x0b": "\\u000b", "\x0c": "\\u000c", "\x1c": "\\u001c", "\x1d": "\\u001d", "\x1e": "\\u001e",
                "\x85": "\\u0085", "\u2028": "\\u2028", "\u2029": "\\u2029"}


def _json_line(row: dict) -> str:
    # allow_nan=False: a NaN would make the line invalid JSON (read_rows refuses one, the reward file's is 0)
    text = json.dumps(row, ensure_ascii=False, allow_nan=False)
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:  # a lone surrogate (e.g. "\ud800") is not UTF-8 text: keep it as a JSON escape
        text = json.dumps(row, ensure_ascii=True, allow_nan=False)
    for ch, esc in _LINE_BREAKS.items():
        text = text.replace(ch, esc)  # only inside JSON strings can they occur, where the escape means the same
    return text + "\n"


def score_file(path: str, out_path: str, cfg: Any) -> ScoreReport:
    if os.path.isdir(out_path):
        raise InputError(f"--out {out_path} is a directory; give a file name")
    if not os.path.isdir(os.path.dirname(os.path.abspath(out_path))):
        raise InputError(f"--out {out_path}: its directory does not exist")
    numbered, errors = read_rows(path)
    report = score_rows(numbered, cfg, source=path)
    report.errors = errors + report.errors
    # written beside the target and renamed in: a failure never leaves a truncated output, a planted link is replaced
    with atomic_open(out_path, "w") as f:
        for r in report.rows:
            f.write(_json_line(r))
    return report

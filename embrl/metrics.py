"""Step metrics under the paper's TensorBoard tags plus embrl's own, to TensorBoard and JSON lines."""

from __future__ import annotations

import json
import os
from typing import Any, Dict, List, Optional


def mean(xs: List[float]) -> float:
    return float(sum(xs) / len(xs)) if xs else 0.0


# the paper's release logged these tags (docs/DESIGN.md "One RFT step", item 4)
PAPER_TAGS = ("train/reward", "train/accuracy_rewards", "train/accuracy_rewards_original", "train/format_rewards",
              "train/response_length", "train/total_length", "train/policy_loss", "train/kl", "train/actor_lr")


class MetricsLogger:
    def __init__(self, output_dir: str, tensorboard: bool = True, jsonl: bool = True, purge_step: Optional[int] = None):
        """purge_step: a resumed run's first step; what an earlier run logged from it on is dropped (TensorBoard's
        purge_step, and the same rows of metrics.jsonl). None is a fresh run: the directory's earlier logs are
        replaced, so that a rerun into the same output_dir does not append a second run's steps to the first's."""
        os.makedirs(output_dir, exist_ok=True)
        self.writer = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(os.path.join(output_dir, "tensorboard"), purge_step=purge_step if purge_step is not None else 0)
        self.jsonl = None
        if jsonl:
            path = os.path.join(output_dir, "metrics.jsonl")
            kept = _rows_before(path, purge_step) if purge_step is not None else []
            self.jsonl = open(path, "w")
            self.jsonl.writelines(kept)
            self.jsonl.flush()

    def log(self, step: int, metrics: Dict[str, Any]) -> None:
        if self.writer is not None:
            for k, v in metrics.items():
                if isinstance(v, (int, float)) and not isinstance(v, bool):
                    self.writer.add_scalar(k, v, step)
            self.writer.flush()
        if self.jsonl is not None:
            self.jsonl.write(json.dumps({"step": step, **metrics}, default=float) + "\n")
            self.jsonl.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
        if self.jsonl is not None:
            self.jsonl.close()


def read_jsonl_metrics(path: str) -> List[Dict[str, Any]]:
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def _rows_before(path: str, step: int) -> List[str]:
    """The lines of a metrics.jsonl whose step is below `step`. A line that does not parse is the torn last write of
    a killed run (the one being resumed): it is dropped, or every later reader of the file would fail on it."""
    if not os.path.isfile(path):
        return []
    kept = []
    with open(path) as f:
        for line in f:
            try:
                row = json.loads(line)
            except ValueError:
                continue
            if isinstance(row, dict) and int(row.get("step", -1)) < step:
                kept.append(line if line.endswith("\n") else line + "\n")
    return kept

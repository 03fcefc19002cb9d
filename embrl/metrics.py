"""Step metrics under the paper's TensorBoard tags plus embrl's own, to TensorBoard and JSON lines."""

from __future__ import annotations

import json
import os
from typing import Any, Dict, List, Optional


def mean(xs: List[float]) -> float:
    return float(sum(xs) / len(xs)) if xs else 0.0


# the paper's release logged these tags (DESIGN.md "One RFT step", item 4)
PAPER_TAGS = ("train/reward", "train/accuracy_rewards", "train/accuracy_rewards_original", "train/format_rewards",
              "train/response_length", "train/total_length", "train/policy_loss", "train/kl", "train/actor_lr")


class MetricsLogger:
    def __init__(self, output_dir: str, tensorboard: bool = True, jsonl: bool = True, purge_step: Optional[int] = None):
        os.makedirs(output_dir, exist_ok=True)
        self.writer = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(os.path.join(output_dir, "tensorboard"), purge_step=purge_step)
        self.jsonl = open(os.path.join(output_dir, "metrics.jsonl"), "a") if jsonl else None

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

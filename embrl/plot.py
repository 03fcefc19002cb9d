"""`embrl plot`: training curves in the manner of the paper's Figure 6 from any run's logs (metrics.jsonl or a
TensorBoard directory), optionally beside the paper's own decoded logs."""

from __future__ import annotations

import json
import os
from typing import Dict, List, Optional, Tuple

PANELS = [
    ("total reward", ["train/reward"]),
    ("accuracy reward", ["train/accuracy_rewards", "train/accuracy_rewards_original"]),
    ("format reward", ["train/format_rewards", "train/format_rewards_original"]),
    ("response length", ["train/response_length"]),
    ("filter pass rate", ["filter/pass_rate"]),
]
LABELS = {"train/accuracy_rewards": "filtered (trained)", "train/accuracy_rewards_original": "original (all generated)",
          "train/format_rewards": "filtered (trained)", "train/format_rewards_original": "original (all generated)"}


def read_series(logdir: str) -> Dict[str, List[Tuple[int, float]]]:
    """tag -> [(step, value)] from metrics.jsonl, else from TensorBoard event files."""
    path = os.path.join(logdir, "metrics.jsonl") if os.path.isdir(logdir) else logdir
    series: Dict[str, List[Tuple[int, float]]] = {}
    if os.path.isfile(path) and path.endswith(".jsonl"):
        with open(path) as f:
            for line in f:
                if line.strip():
                    row = json.loads(line)
                    for k, v in row.items():
                        if k != "step" and isinstance(v, (int, float)):
                            series.setdefault(k, []).append((int(row["step"]), float(v)))
        return series
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    tb = os.path.join(logdir, "tensorboard") if os.path.isdir(os.path.join(logdir, "tensorboard")) else logdir
    acc = EventAccumulator(tb)
    acc.Reload()
    for tag in acc.Tags()["scalars"]:
        series[tag] = [(e.step, e.value) for e in acc.Scalars(tag)]
    if not series:
        raise FileNotFoundError(f"no metrics.jsonl or TensorBoard scalars under {logdir}")
    return series


def smooth(values: List[float], k: int) -> List[float]:
    if k <= 1:
        return values
    out, acc = [], []
    for v in values:
        acc.append(v)
        if len(acc) > k:
            acc.pop(0)
        out.append(sum(acc) / len(acc))
    return out


def plot(logdirs: List[str], out: str, reference: Optional[str] = None, smoothing: int = 1, labels: Optional[List[str]] = None) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [(labels[i] if labels else os.path.basename(os.path.normpath(d)), read_series(d)) for i, d in enumerate(logdirs)]
    ref = None
    if reference:
        with open(reference) as f:
            ref = json.load(f)
    n = len(PANELS) + (1 if ref else 0)
    fig, axes = plt.subplots(1, n, figsize=(4 * n, 3.2))
    for ax, (title, tags) in zip(axes, PANELS):
        for name, series in runs:
            for tag in tags:
                if tag in series:
                    steps, vals = zip(*series[tag])
                    ax.plot(steps, smooth(list(vals), smoothing), label=f"{name}: {LABELS.get(tag, tag.split('/')[-1])}" if len(tags) > 1 or len(runs) > 1 else None)
        ax.set_title(title)
        ax.set_xlabel("step")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=6)
    if ref:
        ax = axes[-1]
        for run, tags in ref.items():
            for tag in ("train/accuracy_rewards", "train/accuracy_rewards_original"):
                if tag in tags:
                    steps, vals = zip(*tags[tag])
                    ax.plot(steps, smooth(list(vals), max(smoothing, 10)), label=f"paper {run[-10:]}: {LABELS[tag]}", linewidth=0.8)
        ax.set_title("paper's logs: accuracy reward")
        ax.set_xlabel("step")
        ax.legend(fontsize=5)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out

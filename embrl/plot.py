"""`embrl plot`: training curves in the manner of the paper's Figure 6 from any run's logs (metrics.jsonl or a
TensorBoard directory), optionally beside the paper's own decoded logs."""

from __future__ import annotations

import json
import math
import os
from typing import Dict, List, Optional, Tuple

from embrl.errors import InputError
from embrl.safe_io import atomic_open, printable, warn

PANELS = [
    ("total reward", ["train/reward"]),
    ("accuracy reward", ["train/accuracy_rewards", "train/accuracy_rewards_original"]),
    ("format reward", ["train/format_rewards", "train/format_rewards_original"]),
    ("response length", ["train/response_length"]),
    ("filter pass rate", ["filter/pass_rate"]),
]
LABELS = {"train/accuracy_rewards": "filtered (trained)", "train/accuracy_rewards_original": "original (all generated)",
          "train/format_rewards": "filtered (trained)", "train/format_rewards_original": "original (all generated)"}
REFERENCE_TAGS = ("train/accuracy_rewards", "train/accuracy_rewards_original")


def _finite(x: object) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _read_jsonl(path: str) -> Dict[str, List[Tuple[int, float]]]:
    """A line that is not a JSON object with a numeric step is skipped, as is a NaN or inf value (a run killed
    mid-write leaves a torn last line); one warning names the file, how many and the first."""
    series: Dict[str, List[Tuple[int, float]]] = {}
    bad, first, dropped = 0, "", 0
    with open(path, "rb") as f:
        for lineno, raw in enumerate(f, 1):
            if not raw.strip():
                continue
            try:
                row = json.loads(raw.decode("utf-8"))
                why = "not a JSON object with a numeric 'step'"
                ok = isinstance(row, dict) and _finite(row.get("step"))
            except (ValueError, RecursionError) as e:  # not UTF-8, not JSON, nested too deeply
                ok, why = False, f"not JSON ({type(e).__name__})"
            if not ok:
                bad += 1
                first = first or f"line {lineno}: {why}"
                continue
            for k, v in row.items():
                if k == "step" or isinstance(v, bool) or not isinstance(v, (int, float)):
                    continue
                if math.isfinite(v):
                    series.setdefault(k, []).append((int(row["step"]), float(v)))
                else:
                    dropped += 1
    if bad:
        warn(f"{path}: skipped {bad} unreadable line(s) (first: {first})")
    if dropped:
        warn(f"{path}: skipped {dropped} NaN or infinite value(s)")
    if not series:
        raise InputError(f"{path} holds no metric rows (JSON objects with a 'step' and numeric values)")
    return series


def read_series(logdir: str) -> Dict[str, List[Tuple[int, float]]]:
    """tag -> [(step, value)] from metrics.jsonl, else from TensorBoard event files."""
    if not os.path.exists(logdir):
        raise InputError(f"--logdir {logdir} does not exist")
    path = os.path.join(logdir, "metrics.jsonl") if os.path.isdir(logdir) else logdir
    if os.path.isdir(path):
        raise InputError(f"{path} is a directory, not a metrics file")
    if os.path.isfile(path) and path.endswith(".jsonl"):
        return _read_jsonl(path)
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    tb = os.path.join(logdir, "tensorboard") if os.path.isdir(os.path.join(logdir, "tensorboard")) else logdir
    series: Dict[str, List[Tuple[int, float]]] = {}
    try:
        acc = EventAccumulator(tb)
        acc.Reload()
        for tag in acc.Tags()["scalars"]:
            series[tag] = [(e.step, e.value) for e in acc.Scalars(tag) if math.isfinite(e.value)]
    except Exception as e:  # tensorboard's reader on a file that is not an event file: whatever it raises, named
        raise InputError(f"{tb}: not readable as TensorBoard events ({type(e).__name__}: {e})") from e
    if not any(series.values()):
        raise InputError(f"no metrics.jsonl or TensorBoard scalars under {logdir}")
    return series


def read_reference(path: str) -> Dict[str, Dict[str, List[Tuple[float, float]]]]:
    """The paper's decoded logs: {run: {tag: [[step, value], ...]}}; only the tags drawn are checked and kept."""
    if os.path.isdir(path):
        raise InputError(f"--reference {path} is a directory; give the decoded logs' JSON file")
    if not os.path.isfile(path):
        raise InputError(f"--reference {path} does not exist")
    try:
        with open(path, "rb") as f:
            ref = json.loads(f.read().decode("utf-8"))
    except (ValueError, RecursionError) as e:
        raise InputError(f"--reference {path} is not JSON ({type(e).__name__}: {getattr(e, 'msg', e)})") from None
    shape = "a JSON object of run -> {tag: [[step, value], ...]}"
    if not isinstance(ref, dict) or not all(isinstance(t, dict) for t in ref.values()):
        raise InputError(f"--reference {path} must be {shape}")
    out: Dict[str, Dict[str, List[Tuple[float, float]]]] = {}
    for run, tags in ref.items():
        for tag in REFERENCE_TAGS:
            if tag not in tags:
                continue
            points = tags[tag]
            if not isinstance(points, list) or not all(isinstance(p, list) and len(p) == 2 for p in points):
                raise InputError(f"--reference {path}: [{printable(run)!r}][{tag!r}] must be a list of [step, value] pairs")
            kept = [(p[0], p[1]) for p in points if _finite(p[0]) and _finite(p[1])]
            if kept:
                out.setdefault(run, {})[tag] = kept
    if not out:
        raise InputError(f"--reference {path} holds none of {', '.join(REFERENCE_TAGS)} (it must be {shape})")
    return out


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
    from matplotlib.backend_bases import FigureCanvasBase

    if labels and len(labels) != len(logdirs):
        raise InputError(f"--labels gives {len(labels)} label(s) for {len(logdirs)} --logdir")
    fmt = os.path.splitext(out)[1][1:].lower() or "png"
    supported = FigureCanvasBase.get_supported_filetypes()
    if fmt not in supported:
        raise InputError(f"--out {out}: an image type matplotlib cannot write ({fmt}); use one of {', '.join(sorted(supported))}")
    runs = [(labels[i] if labels else os.path.basename(os.path.normpath(d)), read_series(d)) for i, d in enumerate(logdirs)]
    ref = read_reference(reference) if reference else None
    n = len(PANELS) + (1 if ref else 0)
    fig, axes = plt.subplots(1, n, figsize=(4 * n, 3.2))
    for ax, (title, tags) in zip(axes, PANELS):
        for name, series in runs:
            for tag in tags:
                if series.get(tag):
                    steps, vals = zip(*series[tag])
                    ax.plot(steps, smooth(list(vals), smoothing), label=f"{name}: {LABELS.get(tag, tag.split('/')[-1])}" if len(tags) > 1 or len(runs) > 1 else None)
        ax.set_title(title)
        ax.set_xlabel("step")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=6)
    if ref:
        ax = axes[-1]
        for run, tags in ref.items():
            for tag in REFERENCE_TAGS:
                if tag in tags:
                    steps, vals = zip(*tags[tag])
                    ax.plot(steps, smooth(list(vals), max(smoothing, 10)), label=f"paper {run[-10:]}: {LABELS[tag]}", linewidth=0.8)
        ax.set_title("paper's logs: accuracy reward")
        ax.set_xlabel("step")
        ax.legend(fontsize=5)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    try:
        with atomic_open(out, "wb") as f:  # renamed in: a planted link at `out` is replaced, never written through
            fig.savefig(f, dpi=110, format=fmt)
    finally:
        plt.close(fig)
    return out

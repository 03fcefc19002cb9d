"""One RFT step's metrics (the names of OpenRLHF's and the paper's logs, `train/*`, `filter/*`, ...) from plain data:
the fill that generated the round, the groups trained, the learner's statistics and the phases' times."""

from __future__ import annotations

from collections import Counter
from typing import Any, Dict, List, Optional

from embrl.buffer import GroupBuffer
from embrl.metrics import mean
from embrl.multiturn import trained_values
from embrl.round_result import Fill

# the learner's statistics and their values when a step reports none
TRAIN_STATS = {"policy_loss": 0.0, "kl": 0.0, "actor_lr": 0.0, "clip_fraction": 0.0, "approx_kl": 0.0, "ratio_mean": 1.0,
               "ratio_max": 1.0, "entropy": 0.0, "grad_norm": 0.0, "is_weight_mean": 1.0, "is_capped_fraction": 0.0}


def logprob_mismatch(samples: List[Any], old: List[Optional[List[float]]]) -> float:
    """Mean engine log-prob minus the learner's on the same tokens (planner tokens only, multi-turn); 0 when the
    engine reported none (the mock's -1 placeholders are not log-probs of anything)."""
    eng = [lp for s in samples for lp in trained_values(s, s.engine_logprobs)]
    own = [lp for s, o in zip(samples, old) for lp in trained_values(s, o)]
    if eng and all(lp <= 0 for lp in eng) and len(eng) == len(own):
        return mean(eng) - mean(own)
    return 0.0


def step_metrics(fill: Fill, groups: List[Any], old: List[Any], train_stats: Dict[str, float], timing: Dict[str, float],
                 version: int) -> Dict[str, Any]:
    results = fill.results
    stats: Dict[str, List[float]] = {}
    reasons: Counter = Counter()
    for r in results:
        for k, v in r.stats.items():
            stats.setdefault(k, []).extend(v)
        reasons.update(r.reasons)
    scored = sum(r.groups for r in results)
    kept = sum(r.kept for r in results)
    trained = [s for g in groups for s in g.samples]
    tokens = sum(len(s.response_ids) for s in trained)
    step_s = timing["step"]  # wall clock: in async mode generation overlaps the rest
    m: Dict[str, Any] = {
        "train/reward": mean([s.reward for s in trained]),
        "train/accuracy_rewards": mean([s.accuracy_reward for s in trained]),
        "train/format_rewards": mean([s.format_reward for s in trained]),
        "train/response_length": mean([len(s.response_ids) for s in trained]),
        "train/total_length": mean([len(s.prompt_ids) + len(s.response_ids) for s in trained]),
    }
    m.update({f"train/{k}": train_stats.get(k, default) for k, default in TRAIN_STATS.items()})
    m.update({
        "filter/groups_scored": scored,
        "filter/groups_kept": kept,
        "filter/generation_rounds": fill.rounds,
        "rollout/policy_version": version,
        "rollout/logprob_mismatch": logprob_mismatch(trained, old),
        "time/generate": fill.generate_seconds,
        "time/score": sum(r.score_seconds for r in results),
        **{f"time/{k}": timing[k] for k in ("logprobs", "train", "sync", "wait_generation", "step")},
        "perf/samples_per_s": len(trained) / step_s if step_s else 0.0,
        "perf/tokens_per_s": tokens / step_s if step_s else 0.0,
        "buffer/groups_trained": len(groups),
        "rollout/images_per_sample": mean([len(s.images) for s in trained]),
    })
    m.update({f"buffer/{k}": v for k, v in GroupBuffer.staleness(groups, version - 1).items()})
    m.update({f"reasons/{k}": v for k, v in reasons.items()})
    if scored:  # a step served from the buffer alone generated nothing: no mean over generated samples
        m.update({"train/accuracy_rewards_original": mean(stats.get("accuracy_original", [])),
                  "train/reward_original": mean(stats.get("reward", [])),
                  "train/format_rewards_original": mean(stats.get("format_reward", [])),
                  "filter/pass_rate": kept / scored,
                  "filter/generated_per_trained": (sum(len(r.stats["reward"]) for r in results) / len(trained)) if trained else 0.0})
    return m


SUMMARY_COLUMNS = [("step", "step", "{:>4}"), ("reward", "train/reward", "{:>7.3f}"), ("acc", "train/accuracy_rewards", "{:>6.3f}"),
                   ("acc_orig", "train/accuracy_rewards_original", "{:>8.3f}"), ("format", "train/format_rewards", "{:>6.3f}"),
                   ("pass", "filter/pass_rate", "{:>5.2f}"), ("loss", "train/policy_loss", "{:>8.4f}"), ("gen_s", "time/generate", "{:>6.2f}"),
                   ("lp_s", "time/logprobs", "{:>5.2f}"), ("train_s", "time/train", "{:>7.2f}"), ("sync_s", "time/sync", "{:>6.2f}")]


def format_summary(summary: Dict[str, Any]) -> str:
    """A run's steps as a table (the dry run prints it), the time per phase, and where its checkpoint and logs are."""
    hist = summary.get("history", [])
    if not hist:
        return "no step ran"
    cols = SUMMARY_COLUMNS
    lines = [" ".join(f"{c[0]:>{len(c[2].format(0) if 'd' in c[2] else c[2].format(0.0))}}" for c in cols)]
    lines += [" ".join(c[2].format(h.get(c[1], float("nan"))) for c in cols) for h in hist]
    totals = {k: sum(h[k] for h in hist) for k in ("time/generate", "time/logprobs", "time/train", "time/sync", "time/step")}
    lines.append("time per phase (s): " + ", ".join(f"{k.split('/')[1]} {v:.2f}" for k, v in totals.items()))
    lines.append(f"checkpoint: {summary.get('checkpoint')}  logs: {summary.get('output_dir')}")
    return "\n".join(lines)

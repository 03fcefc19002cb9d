"""The miniature reproduction's results table: means and spreads over seeds per subset (the evaluation's own
pooled "all" row included)."""

import os

import pytest

from launch.repro import aggregate, markdown


def _summ(success, progress, episodes=4, errors=1, fmt=0.4):
    return {"episodes": episodes, "success_rate": success, "progress_rate": progress, "env_steps": 5.0, "planner_output_errors": errors,
            "invalid_action_ratio": 0.5, "format_reward_mean": fmt}


def test_seed_means_spreads_and_pooled_rates():
    results = {"sft": {0: {"base": _summ(0.25, 0.5), "long": _summ(0.0, 0.1, episodes=2, errors=3), "all": _summ(1 / 6, 0.37, episodes=6, errors=4)},
                       1: {"base": _summ(0.75, 0.7), "long": _summ(0.5, 0.3, episodes=2, errors=1), "all": _summ(2 / 3, 0.57, episodes=6, errors=2)}}}
    table = aggregate(results)
    base = table["sft"]["base"]
    assert base["success_rate"] == pytest.approx(0.5) and base["success_rate_std"] == pytest.approx(0.25)
    assert base["progress_rate"] == pytest.approx(0.6) and base["progress_rate_std"] == pytest.approx(0.1)
    assert table["sft"]["long"]["planner_output_errors"] == pytest.approx(2.0) and base["episodes"] == 4
    pooled = table["sft"]["all"]
    assert pooled["episodes"] == 6 and pooled["success_rate"] == pytest.approx((1 / 6 + 2 / 3) / 2)
    assert pooled["success_rate_std"] == pytest.approx(0.25) and pooled["planner_output_errors"] == pytest.approx(3.0)
    md = markdown(table, {"seeds": [0, 1], "shared_sft": True, "rft_action_space": "eb_alfred", "eval_splits": "splits.json"})
    assert "| sft | base | 4 | 0.500 ± 0.250 | 0.600 ± 0.100 | 5.0 | 1.0 | 0.500 | 0.400 |" in md
    assert "| sft | all | 6 | 0.417 ± 0.250 | " in md and "one SFT model for all seeds" in md


def test_a_summary_without_format_metrics_still_renders():
    s = _summ(0.0, 0.0)
    del s["format_reward_mean"], s["invalid_action_ratio"]
    md = markdown(aggregate({"expert": {0: {"base": s}}}), {"seeds": [0], "rft_action_space": "rft225", "eval_splits": None, "eval_src": "x"})
    assert "| expert | base | 1 |" not in md and "| expert | base | 4 | 0.000 ± 0.000 | 0.000 ± 0.000 | 5.0 | 1.0 | - | - |" in md


def test_reuse_keeps_a_seeds_finished_base_and_sft(tmp_path, monkeypatch):
    """repro.reuse: a per-seed base and SFT model already in the out_dir are not trained again; without reuse, or
    with the SFT model missing, they are."""
    import embrl.sft
    import launch.repro as repro
    from embrl.config import load_config

    cfg = load_config(None, [])
    calls = []

    def fake_build(cfg, out, seed):
        calls.append(("base", out))
        os.makedirs(out, exist_ok=True)
        open(os.path.join(out, "config.json"), "w").close()
        return out

    def fake_sft(cfg, progress=False):
        out = os.path.join(cfg.sft.output_dir, "model")
        calls.append(("sft", out))
        os.makedirs(out, exist_ok=True)
        open(os.path.join(out, "config.json"), "w").close()
        return {"model": out}

    monkeypatch.setattr(repro, "_build_base", fake_build)
    monkeypatch.setattr(embrl.sft, "run_sft", fake_sft)
    sd = str(tmp_path / "seed0")
    first = repro._base_and_sft(cfg, cfg.repro, str(tmp_path / "data"), sd, 0)
    assert [c[0] for c in calls] == ["base", "sft"]
    cfg.repro.reuse = True
    assert repro._base_and_sft(cfg, cfg.repro, str(tmp_path / "data"), sd, 0) == first and len(calls) == 2
    os.remove(os.path.join(sd, "sft", "model", "config.json"))
    repro._base_and_sft(cfg, cfg.repro, str(tmp_path / "data"), sd, 0)
    assert [c[0] for c in calls] == ["base", "sft", "base", "sft"]

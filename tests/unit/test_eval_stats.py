"""Error bars: the interval and test functions against textbook values, and the summaries and tables that carry them
(the evaluation's per-subset summary and table, the repro's tables and its paired comparisons)."""

import json
import os

import pytest

from embrl.evaluation.stats import bootstrap_mean_ci, detectable_difference, fmt_ci, paired, sign_test_p, wilson


def test_wilson_against_textbook_values():
    assert wilson(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-3)
    assert wilson(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-3)
    assert wilson(10, 10) == pytest.approx((0.7225, 1.0), abs=1e-3)
    assert wilson(0, 10)[0] == 0.0 and wilson(10, 10)[1] == 1.0  # exact at the ends, no ulp below 0 or above 1
    assert wilson(1, 1) == pytest.approx((0.2065, 1.0), abs=1e-3)  # one episode: wide, never zero width
    assert wilson(0, 0) is None
    lo, hi = wilson(40, 100)
    assert lo < 0.4 < hi and hi - lo < wilson(4, 10)[1] - wilson(4, 10)[0]  # more episodes, narrower


def test_sign_test_exact_binomial():
    assert sign_test_p(8, 2) == pytest.approx(0.109375, abs=1e-12)
    assert sign_test_p(2, 8) == sign_test_p(8, 2)  # two-sided
    assert sign_test_p(10, 0) == pytest.approx(2 / 1024)
    assert sign_test_p(0, 0) == 1.0 and sign_test_p(3, 3) == 1.0
    assert 0 < sign_test_p(600, 400) < 1e-9  # large counts stay exact instead of underflowing


def test_paired_over_the_common_episodes():
    a = {f"e{i}": 1.0 for i in range(8)} | {"e8": 0.0, "e9": 0.0, "e10": 1.0, "only_a": 1.0}
    b = {f"e{i}": 0.0 for i in range(8)} | {"e8": 1.0, "e9": 1.0, "e10": 1.0, "only_b": 0.0}
    r = paired(a, b)
    assert (r["n"], r["wins"], r["losses"], r["ties"]) == (11, 8, 2, 1)
    assert r["p_value"] == pytest.approx(0.109375) and r["mean_difference"] == pytest.approx(6 / 11)
    assert (r["only_a"], r["only_b"]) == (1, 1)
    none = paired({"x": 1.0}, {"y": 1.0})
    assert (none["n"], none["p_value"], none["mean_difference"]) == (0, 1.0, None)


def test_bootstrap_is_deterministic_contains_the_mean_and_narrows():
    small = [0.0, 0.5, 1.0, 0.25, 0.75, 0.0, 1.0, 0.5]
    lo, hi = bootstrap_mean_ci(small, seed=3)
    assert lo < sum(small) / len(small) < hi
    assert bootstrap_mean_ci(small, seed=3) == (lo, hi)
    assert bootstrap_mean_ci(small, seed=4) != (lo, hi)  # the seed is used
    big = small * 16
    blo, bhi = bootstrap_mean_ci(big, seed=3)
    assert blo < sum(big) / len(big) < bhi and bhi - blo < (hi - lo) / 2  # 16x the episodes: about a quarter the width
    assert bootstrap_mean_ci([0.3] * 5) == (0.3, 0.3) and bootstrap_mean_ci([0.7]) == (0.7, 0.7)
    assert bootstrap_mean_ci([]) is None


def test_detectable_difference():
    # (z_0.975 + z_0.8) * sqrt(0.5 / n) = 2.8016 * sqrt(0.5 / n)
    assert detectable_difference(50) == pytest.approx(0.2802, abs=1e-3)
    assert detectable_difference(12) == pytest.approx(0.5719, abs=1e-3)
    assert detectable_difference(200) < detectable_difference(50) and detectable_difference(1) == 1.0
    assert detectable_difference(0) is None
    assert fmt_ci(None) == "-" and fmt_ci([0.1, 0.25]) == "[0.100, 0.250]"


def _record(subset, index, success, progress, task=None):
    return {"task": task or f"t{index}", "subset": subset, "index": index, "task_success": float(success), "task_progress": progress,
            "num_steps": 4, "planner_steps": 1, "planner_output_error": 0, "num_invalid_actions": 0, "protocol": "embodiedbench",
            "format_rewards": [0.5], "trajectory": []}


def test_parity_protocol_summary_carries_the_intervals_and_keeps_its_keys():
    """EmbodiedBench's summary (summarize_result.py 6 `average_json_values`) is the plain mean of each key over the
    episodes; embrl's keeps those means and adds the 95% intervals (issue 47 item 8)."""
    from embrl.evaluation.protocol import summarize

    recs = [_record("base", i, i < 5, i / 10) for i in range(10)] + [_record("long", i, 0, 0.0) for i in range(4)]
    s = summarize(recs)
    for name in ("base", "long", "all"):
        assert {"episodes", "success_rate", "progress_rate", "env_steps", "invalid_action_ratio", "planner_output_errors",
                "empty_plans", "planner_steps", "parseable_fraction", "format_reward_mean", "success_ci", "progress_ci"} <= set(s[name])
        json.dumps(s[name])  # summary.json keeps them
    assert s["base"]["success_rate"] == 0.5 and s["base"]["success_ci"] == pytest.approx([0.2366, 0.7634], abs=1e-3)
    lo, hi = s["base"]["progress_ci"]
    assert s["base"]["progress_rate"] == pytest.approx(0.45) and lo < 0.45 < hi
    assert s["long"]["success_ci"] == pytest.approx([0.0, 0.4899], abs=1e-3) and s["long"]["progress_ci"] == [0.0, 0.0]
    assert s["all"]["success_ci"] == pytest.approx(list(wilson(5, 14)))
    assert summarize(recs) == s  # the bootstrap is seeded: the same records, the same summary


def test_parity_eval_table_prints_each_rate_with_its_interval():
    from embrl.evaluation.protocol import summarize
    from embrl.evaluation.runner import summary_table

    table = summary_table(summarize([_record("base", i, i < 5, 1.0 if i < 5 else 0.5) for i in range(10)]))
    row = next(x for x in table.splitlines() if x.startswith("| base |"))
    assert row.startswith("| base | 10 | 0.500 [0.237, 0.763] | 0.750 [") and row.count("|") == 10
    assert "success rate [95% CI]" in table and "0.626 at 10 episodes" in table  # 2.8016 * sqrt(0.05)
    old = {"base": {"episodes": 4, "success_rate": 0.25, "progress_rate": 0.5, "env_steps": 3.0, "invalid_action_ratio": 0.0,
                    "planner_output_errors": 0, "parseable_fraction": 1.0, "format_reward_mean": 0.5}}
    assert "| base | 4 | 0.250 | 0.500 | 3.00 |" in summary_table(old)  # a summary from before the intervals: no made-up one


def _write_eval(folder, outcomes):
    """Records as runner._evaluate writes them: episodes/<subset>/<index>__<task>.json."""
    for subset, rows in outcomes.items():
        d = os.path.join(folder, "episodes", subset)
        os.makedirs(d, exist_ok=True)
        for i, (s, p) in enumerate(rows):
            with open(os.path.join(d, f"{i:03d}__t{i}.json"), "w") as f:
                json.dump(_record(subset, i, s, p), f)


def test_parity_repro_tables_carry_intervals_and_pair_models_by_episode(tmp_path):
    from embrl.evaluation.protocol import summarize
    from launch.repro import aggregate, compare, episode_outcomes, markdown, side_by_side

    # sft fails the first 8 of 10 "base" episodes that sft_rft solves, solves 2 that it fails; both fail "long"
    runs = {"sft": {"base": [(0, 0.2)] * 8 + [(1, 1.0)] * 2, "long": [(0, 0.0)] * 3},
            "sft_rft": {"base": [(1, 1.0)] * 8 + [(0, 0.5)] * 2, "long": [(0, 0.0)] * 3}}
    results, episodes = {}, {}
    for name, outcomes in runs.items():
        folder = str(tmp_path / "seed0" / "eval" / name)
        _write_eval(folder, outcomes)
        episodes[name] = {0: episode_outcomes(folder)}
        results[name] = {0: summarize([_record(sub, i, s, p) for sub, rows in outcomes.items() for i, (s, p) in enumerate(rows)])}
    assert set(episodes["sft"][0]) == {"base", "long", "all"} and len(episodes["sft"][0]["all"]) == 13
    table = aggregate(results, episodes)
    r = table["sft_rft"]["base"]
    assert r["ci_from"] == "episodes" and r["success_ci"] == pytest.approx([0.4902, 0.9433], abs=1e-3)  # Wilson 8/10
    assert r["progress_rate"] == pytest.approx(0.9) and r["progress_ci"][0] < 0.9 < r["progress_ci"][1]
    assert r["detectable_difference"] == pytest.approx(0.626, abs=1e-3)
    pairs = compare(episodes)
    base = pairs["sft_rft vs sft"]["base"]
    assert (base["n"], base["wins"], base["losses"], base["ties"]) == (10, 8, 2, 0) and base["p_value"] == pytest.approx(0.109375)
    assert pairs["sft_rft vs sft"]["long"]["ties"] == 3 and list(pairs["sft_rft vs sft"]) == ["all", "base", "long"]
    assert "sft vs base" not in pairs  # only models both run
    md = markdown(table, {"seeds": [0], "shared_sft": True, "rft_action_space": "eb_alfred", "eval_splits": "s.json", "paired": pairs})
    assert "| sft_rft | base | 10 | 0.800 ± 0.000 | 0.900 ± 0.000 | 4.0 | 0.0 | 0.000 | 0.500 | [0.490, 0.943] | [0.750, 1.000] | 0.626 |" in md
    assert "| sft_rft vs sft | base | 10 | 8 / 2 / 0 | 0.109 | +0.600 | +0.540 | 0.626 |" in md
    assert "McNemar" in md and "95% CI: over the episodes" in md
    lines = side_by_side({"eb_alfred": table})
    i = next(j for j, x in enumerate(lines) if x.startswith("| sft_rft |"))
    assert lines[i + 1].startswith("| sft_rft: 95% CI | [") and lines[i + 1].count("|") == lines[i].count("|")


def test_repro_intervals_without_episode_records_come_from_the_counts():
    """Summaries reused from before the records were read (or the intervals existed): success from the rate and
    n, progress only from one evaluation's own interval, nothing paired."""
    from launch.repro import aggregate, markdown

    summ = {"episodes": 10, "success_rate": 0.5, "progress_rate": 0.5, "env_steps": 5.0, "planner_output_errors": 0}
    one = aggregate({"sft": {0: {"base": dict(summ, progress_ci=[0.3, 0.7])}}})["sft"]["base"]
    assert one["ci_from"] == "counts" and one["success_ci"] == pytest.approx([0.2366, 0.7634], abs=1e-3) and one["progress_ci"] == [0.3, 0.7]
    two = aggregate({"sft": {0: {"base": dict(summ, success_rate=0.4)}, 1: {"base": dict(summ, success_rate=0.6)}}})["sft"]["base"]
    assert two["success_ci"] == pytest.approx(list(wilson(5, 10))) and two["progress_ci"] is None
    md = markdown({"sft": {"base": two}}, {"seeds": [0, 1], "rft_action_space": "eb_alfred", "eval_splits": "s", "paired": {}})
    assert "| [0.237, 0.763] | - | 0.626 |" in md and "paired comparisons: none" in md


def test_a_copied_seed_adds_no_episodes(tmp_path):
    """A shared greedy model's later seeds copy the first seed's summary; their episodes must not count twice."""
    from launch.repro import _keep_outcomes

    folder = str(tmp_path / "seed0" / "eval" / "sft")
    _write_eval(folder, {"base": [(1, 1.0), (0, 0.0)]})
    summ = {"base": {"episodes": 2}}
    res, store = {"sft": {0: summ, 1: summ}}, {}
    _keep_outcomes(store, res, "sft", 0, 0, folder)
    _keep_outcomes(store, res, "sft", 1, 0, str(tmp_path / "seed1" / "eval" / "sft"))
    assert list(store["sft"]) == [0] and len(store["sft"][0]["base"]) == 2
    res["sft"][1] = dict(summ)  # evaluated again: its own records count
    _keep_outcomes(store, res, "sft", 1, 0, folder)
    assert list(store["sft"]) == [0, 1]

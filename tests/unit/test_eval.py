"""The EmbodiedBench protocol: plan -> execute until an action fails -> replan; summaries match the records."""

import json
import os
import subprocess
import sys

import pytest

from embrl.config import load_config
from embrl.evaluation.policies import ExpertPolicy
from embrl.evaluation.runner import evaluate
from tests.conftest import ROOT, SUBSET_VALID, shared_path


class WrongThenExpert:
    """First plan: a valid action, then an invalid one, then one that must not run (it would count as a second
    invalid action); then the expert's rest."""

    name = "scripted"

    def __init__(self):
        self.expert = ExpertPolicy()
        self.calls = 0

    def plan(self, states):
        self.calls += 1
        out = []
        for st in states:
            if st.planner_steps == 0:
                first = st.episode.expert_actions[0]
                plan = [{"action_id": st.env.action_space.id_of(first), "action_name": first},
                        {"action_id": st.env.action_space.id_of("put down the object in hand"), "action_name": "put down the object in hand"},
                        {"action_id": 99999, "action_name": "fly to the moon"}]
                out.append(json.dumps({"executable_plan": plan}))
            else:
                out += self.expert.plan([st])
        return out


def write_prompt_files(folder, system="SYSTEM 0 ~ {}: {}.\n\n{}\n## Guidelines", examples=("Human instruction: a.\nOutput: {}",)):
    """Stand-ins for EmbodiedBench's prompt files (not shipped) in their shape: three slots, lists of strings."""
    os.makedirs(folder, exist_ok=True)
    with open(os.path.join(folder, "eb_alfred_system_prompt.txt"), "w") as f:
        f.write(system)
    for name in ("eb_alfred_examples.json", "eb_alfred_long_horizon_examples.json"):
        with open(os.path.join(folder, name), "w") as f:
            json.dump(list(examples), f)
    return str(folder)


def _cfg(tmp_path, *extra):
    return load_config(None, [f"eval.src={SUBSET_VALID}", f"eval.out={tmp_path}/eval", *extra])


def test_replanning_after_an_invalid_action(tmp_path):
    res = evaluate(_cfg(tmp_path, "eval.max_episodes=12"), policy=WrongThenExpert())
    recs = [json.load(open(os.path.join(tmp_path, "eval", "episodes", "base", f))) for f in sorted(os.listdir(tmp_path / "eval" / "episodes" / "base"))]
    assert len(recs) == 12 and all(r["task_success"] == 1.0 for r in recs)
    for r in recs:
        assert r["planner_steps"] == 2 and r["num_invalid_actions"] == 1
        assert r["trajectory"][1]["success"] is False and "not holding" in r["trajectory"][1]["env_feedback"]
        assert all(h["action_name"] != "fly to the moon" for h in r["trajectory"])  # the rest of a failed plan is dropped
    s = res["summary"]["base"]
    assert s["success_rate"] == 1.0 and s["env_steps"] == pytest.approx(sum(r["num_steps"] for r in recs) / 12)
    # EmbodiedBench's ratio: per episode, then averaged (embrl_v0 pooled the steps)
    assert s["invalid_action_ratio"] == pytest.approx(sum(1 / r["num_steps"] for r in recs) / 12)
    assert s["invalid_action_ratio"] != pytest.approx(12 / sum(r["num_steps"] for r in recs))
    # both plans parse; the first names an unknown action, so it loses that part of the format reward
    assert all(len(r["format_rewards"]) == 2 and r["format_rewards"][0] < r["format_rewards"][1] for r in recs)
    assert s["parseable_fraction"] == 1.0 and s["format_reward_mean"] == pytest.approx(sum(sum(r["format_rewards"]) for r in recs) / 24)


def test_expert_and_random_policies_through_the_cli(tmp_path):
    for policy, check in (("expert", lambda s: s["success_rate"] == 1.0), ("random", lambda s: s["success_rate"] <= 0.05)):
        p = subprocess.run([sys.executable, "-m", "launch.cli", "eval", f"eval.policy={policy}", f"eval.src={SUBSET_VALID}", f"eval.out={tmp_path}/{policy}"],
                           cwd=ROOT, capture_output=True, text=True)
        assert p.returncode == 0, p.stderr
        assert "| base | 70 |" in p.stdout
        summary = json.load(open(tmp_path / policy / "summary.json"))
        assert check(summary["summary"]["base"]), summary
        assert summary["backend"] is None  # no model, no engine
        assert 0 < summary["seconds"] < 120
        # every invalid action, by the rule it broke (random actions: mostly objects the scene does not hold)
        invalid = sum(json.load(open(f))["num_invalid_actions"] for f in (tmp_path / policy / "episodes").glob("*/*.json"))
        assert sum(summary["invalid_actions"].values()) == invalid and (invalid == 0) == (policy == "expert")
        if policy == "random":
            top = next(iter(summary["invalid_actions"]))
            assert "X" in top and "Cart" not in str(summary["invalid_actions"]), summary["invalid_actions"]
            assert "invalid actions: rule broken" in open(tmp_path / policy / "summary.md").read()


def test_invalid_feedback_is_counted_by_the_rule_it_states():
    from embrl.evaluation.invalid import feedback_rule, invalid_action_rules

    assert feedback_rule("Last action is invalid. Cannot find Cart: there is no Cart in the scene.") == "Cannot find X: there is no X in the scene."
    assert feedback_rule("Last action is invalid. The robot is already holding the Kettle_3; put it down before picking up another object.") == \
        "The robot is already holding the X; put it down before picking up another object."
    assert feedback_rule("Last action is invalid. 'get up the object in hand' is not in the action space.") == "'<action>' is not in the action space."
    recs = [{"trajectory": [{"success": False, "env_feedback": "Last action is invalid. The Spoon is not near the robot; find it first."},
                            {"success": True, "env_feedback": "Last action executed successfully."}]},
            {"trajectory": [{"success": False, "env_feedback": "Last action is invalid. The Pot is not near the robot; find it first."},
                            {"success": False, "env_feedback": "Last action is invalid. The robot is not holding any object."}]}, {"trajectory": []}]
    assert invalid_action_rules(recs) == {"The X is not near the robot; find it first.": 2, "The robot is not holding any object.": 1}


@pytest.mark.skipif(not os.path.exists(shared_path("data", "embodiedbench", "eb_alfred_splits.json")), reason="needs ../shared")
def test_expert_on_the_six_eb_alfred_subsets(tmp_path):
    cfg = _cfg(tmp_path, f"eval.src={shared_path('data', 'alfred', 'alfred_valid_seen.jsonl')}",
               f"eval.splits={shared_path('data', 'embodiedbench', 'eb_alfred_splits.json')}", "eval.policy=expert")
    res = evaluate(cfg)
    subsets = {"base", "common_sense", "complex_instruction", "long_horizon", "spatial", "visual_appearance"}
    assert subsets <= set(res["summary"])
    assert all(res["summary"][k]["success_rate"] >= 0.99 for k in subsets) and res["summary"]["all"]["episodes"] == 300
    # subsets repeat trajectories under other instructions: every episode keeps its own record
    assert sum(len(os.listdir(tmp_path / "eval" / "episodes" / k)) for k in subsets) == 300


def test_model_policy_runs_batched_and_summary_matches_records(tmp_path):
    model = tmp_path / "m"
    subprocess.run([sys.executable, "-m", "launch.cli", "model", "tiny", "--kind", "qwen2", "--out", str(model)], cwd=ROOT, check=True, capture_output=True)
    prompts = write_prompt_files(tmp_path / "prompts")
    res = evaluate(_cfg(tmp_path, f"model.path={model}", "eval.max_episodes=6", "eval.max_new_tokens=12", "resources.use_gpu=false",
                        f"eval.prompt_dir={prompts}"))
    recs = [json.load(open(os.path.join(tmp_path, "eval", "episodes", "base", f))) for f in os.listdir(tmp_path / "eval" / "episodes" / "base")]
    s = res["summary"]["base"]
    assert s["episodes"] == len(recs) == 6
    assert s["success_rate"] == pytest.approx(sum(r["task_success"] for r in recs) / 6)
    assert s["progress_rate"] == pytest.approx(sum(r["task_progress"] for r in recs) / 6)
    assert s["planner_output_errors"] == sum(r["planner_output_error"] for r in recs)
    assert all(r["planner_steps"] >= 1 and r["last_output"] for r in recs)  # the model was asked, and answered
    outputs = sum(r["planner_steps"] for r in recs)
    assert s["parseable_fraction"] == pytest.approx((outputs - s["planner_output_errors"]) / outputs)
    assert s["format_reward_mean"] == pytest.approx(sum(x for r in recs for x in r["format_rewards"]) / outputs)


def test_spread_pick_takes_episodes_evenly_over_each_subset(tmp_path):
    """eval.episode_pick=spread: n episodes at even strides from each subset's first, recorded under their place in
    the subset; the default takes the first n, as before."""
    from embrl.evaluation.tasks import picked

    assert picked(50, 5, "spread") == [0, 10, 20, 30, 40] and picked(50, 5) == [0, 1, 2, 3, 4]
    assert picked(7, 3, "spread") == [0, 2, 4] and picked(3, 5, "spread") == [0, 1, 2] and picked(4, None, "spread") == [0, 1, 2, 3]
    uids = sorted(f"{r['task_dir']}/{r['trial']}" for r in map(json.loads, open(SUBSET_VALID)))[:9]
    splits = tmp_path / "splits.json"
    splits.write_text(json.dumps({"a": [{"task": u, "instruction": f"task {i}"} for i, u in enumerate(uids)],
                                  "b": [{"task": u, "instruction": f"other {i}"} for i, u in enumerate(uids[:4])]}))
    runs = {}
    for pick in ("first", "spread"):
        out = tmp_path / pick
        res = evaluate(load_config(None, [f"eval.src={SUBSET_VALID}", f"eval.splits={splits}", f"eval.out={out}", "eval.policy=expert",
                                          "eval.max_episodes=3", f"eval.episode_pick={pick}"]))
        runs[pick] = {s: sorted(os.listdir(out / "episodes" / s)) for s in ("a", "b")}
        assert res["episodes"] == 6 and (res["max_episodes"], res["episode_pick"]) == (3, pick)
        recs = [json.load(open(out / "episodes" / "a" / f)) for f in runs[pick]["a"]]
        assert [r["instruction"] for r in recs] == [f"task {r['index']}" for r in recs]
        assert [r["task"] for r in recs] == [uids[r["index"]] for r in recs]
    assert [f[:3] for f in runs["first"]["a"]] == ["000", "001", "002"]
    assert [f[:3] for f in runs["spread"]["a"]] == ["000", "003", "006"]
    assert [f[:3] for f in runs["spread"]["b"]] == ["000", "001", "002"]
    # evaluated again into the first run's folder: its records are the new run's only, a user's file stays
    (tmp_path / "first" / "episodes" / "a" / "notes.txt").write_text("mine")
    evaluate(load_config(None, [f"eval.src={SUBSET_VALID}", f"eval.splits={splits}", f"eval.out={tmp_path / 'first'}", "eval.policy=expert",
                                "eval.max_episodes=2", "eval.episode_pick=spread", "eval.subsets=[a]"]))
    left = sorted(os.listdir(tmp_path / "first" / "episodes" / "a"))
    assert [f[:5] for f in left] == ["000__", "004__", "notes"] and os.listdir(tmp_path / "first" / "episodes" / "b") == []
    with pytest.raises(Exception, match="eval.episode_pick"):
        load_config(None, ["eval.episode_pick=random"])

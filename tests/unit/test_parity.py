"""Parity with EmbodiedBench (issue 19): for each protocol rule, an input on which embrl's earlier reading
(`embrl_v0`) and EmbodiedBench's (`embodiedbench`) differ, with EmbodiedBench's outcome asserted."""

import json
import os

import pytest

from embrl.config import load_config
from embrl.eb_prompts import eb_prompt, load_prompt_files
from embrl.envs.alfred_env import AlfredEnv, Goal, InvalidAction, SymbolicWorld, embodiedbench_space, goal_conditions
from embrl.envs.alfred_goals import alfred_goal_conditions
from embrl.envs.episode import build_episode
from embrl.envs.scene import Scene
from embrl.evaluation.policies import ExpertPolicy
from embrl.evaluation.protocol import BAD_FIRST_ID, EMPTY_PLAN, UNREADABLE, plan_ids
from embrl.evaluation.runner import evaluate
from embrl.evaluation.tasks import load_tasks
from embrl.prompts import eval_prompt
from tests.conftest import SUBSET_VALID, shared_path
from tests.unit.test_env import kitchen

EB = shared_path("data", "embodiedbench")
HAVE_EB = os.path.exists(os.path.join(EB, "eb_alfred_splits.json"))
needs_shared = pytest.mark.skipif(not HAVE_EB, reason="needs ../shared")


def _world(protocol, scene=None):
    return SymbolicWorld(scene or kitchen(), protocol)


def _progress(world, goal):
    s, t = alfred_goal_conditions(world, goal)
    return s / t


# ---------------------------------------------------------------------------------------------- 1. goal conditions


def test_parity_goal_conditions_heat_task_has_three_conditions():
    world = _world("embodiedbench")
    world.ent("Apple").hot = True  # heated, not yet in place
    goal = Goal("pick_heat_then_place_in_recep", "Apple", parent_target="DiningTable")
    assert goal_conditions(world, goal) == [True, False]  # v0: 1 of 2
    assert alfred_goal_conditions(world, goal) == (1, 3)  # ALFRED: in place, heated, both


def test_parity_goal_conditions_substring_types_and_pick_two_in_one_receptacle():
    s = kitchen()
    s.add("Desk", fixed=True)
    s.add("Pencil", fixed=False, parent="Desk")
    world = _world("embodiedbench", s)
    pen = Goal("pick_and_place_simple", "Pen", parent_target="Desk")
    assert goal_conditions(world, pen) == [False] and alfred_goal_conditions(world, pen) == (1, 1)  # Pen matches Pencil
    world.ent("Apple").parent, world.ent("Apple_2").parent = "Cabinet", "Cabinet_2"  # two cabinets, one apple each
    two = Goal("pick_two_obj_and_place", "Apple", parent_target="Cabinet")
    assert goal_conditions(world, two) == [True, True]  # v0: success with the two apples in two cabinets
    assert alfred_goal_conditions(world, two) == (1, 2)  # the most in ONE receptacle
    world.ent("Cabinet").is_open = True
    world.act("find a Apple")
    world.act("slice the Apple")  # AI2-THOR cuts it into slices, two of them in this cabinet
    two_sliced = Goal("pick_two_obj_and_place", "Apple", parent_target="Cabinet", sliced=True)
    # ALFRED tasks.py 222-231: min(slices, 2) of 2, and the most slices in ONE cabinet: two slices of one apple fill it
    assert alfred_goal_conditions(world, two_sliced) == (4, 4)


def test_parity_goal_conditions_look_at_needs_the_lamp_where_the_robot_is():
    world = _world("embodiedbench")
    world.ent("DeskLamp").is_on = True
    world.act("find a Apple")
    world.act("pick up the Apple")
    goal = Goal("look_at_obj_in_light", "Apple", toggle_target="DeskLamp")
    assert goal_conditions(world, goal) == [True, True]  # v0: any lamp on anywhere
    assert alfred_goal_conditions(world, goal) == (1, 2)
    world.act("find a DeskLamp")
    assert alfred_goal_conditions(world, goal) == (2, 2)


def test_parity_goal_conditions_movable_receptacle_has_three():
    world = _world("embodiedbench")
    world.ent("Apple").parent = "Pan"  # Pan is on the CounterTop
    goal = Goal("pick_and_place_with_movable_recep", "Apple", parent_target="DiningTable", mrecep_target="Pan")
    assert goal_conditions(world, goal) == [True, False]
    assert alfred_goal_conditions(world, goal) == (1, 3)


@needs_shared
def test_parity_goal_progress_at_the_start_and_halfway_on_recorded_episodes():
    tasks = load_tasks(shared_path("data", "alfred", "alfred_valid_seen.jsonl"), os.path.join(EB, "eb_alfred_splits.json"), [], None)
    differ = 0
    for t in tasks:
        envs = {p: build_episode(t.record, t.instruction, protocol=p).make_env(render=False) for p in ("embrl_v0", "embodiedbench")}
        differ += envs["embrl_v0"].progress != envs["embodiedbench"].progress
    assert differ >= 30  # the two rule sets disagree on many starts (distractors removed on the new side)


# ---------------------------------------------------------------------------------------------- 2. parse failures


class Scripted:
    """Outputs `first` for the first k calls of each episode, then the expert's plan."""

    name = "scripted"

    def __init__(self, first, k=1):
        self.first, self.k, self.expert = first, k, ExpertPolicy()

    def plan(self, states):
        return [self.first if st.planner_steps < self.k else self.expert.plan([st])[0] for st in states]


def _run(tmp_path, protocol, policy, n=3):
    cfg = load_config(None, [f"eval.src={SUBSET_VALID}", f"eval.out={tmp_path}/{protocol}", f"eval.max_episodes={n}", f"eval.protocol={protocol}"])
    res = evaluate(cfg, policy=policy)
    d = tmp_path / protocol / "episodes" / "base"
    return res["summary"]["base"], [json.load(open(d / f)) for f in sorted(os.listdir(d))]


def test_parity_unreadable_plan_costs_one_invalid_action_and_replans(tmp_path):
    s_old, _ = _run(tmp_path, "embrl_v0", Scripted("I think I should find the apple"))
    assert s_old["success_rate"] == 0.0 and s_old["planner_output_errors"] == 3  # v0: the episode ended
    s, recs = _run(tmp_path, "embodiedbench", Scripted("I think I should find the apple"))
    assert s["success_rate"] == 1.0 and s["planner_output_errors"] == 3
    for r in recs:
        assert r["num_invalid_actions"] == 1 and r["planner_steps"] == 2 and r["planner_output_error"] == 1
        assert r["trajectory"][0]["success"]  # nothing entered the history for the unreadable call


def test_parity_unreadable_until_the_invalid_limit_records_progress_zero(tmp_path):
    s, recs = _run(tmp_path, "embodiedbench", Scripted("not json", k=99), n=2)
    for r in recs:
        assert r["num_invalid_actions"] == 10 and r["planner_output_error"] == 10 and r["num_steps"] == 0
        assert r["planner_steps"] == 10 and r["task_progress"] == 0.0 and r["trajectory"] == []
    assert s["invalid_action_ratio"] == 0.0  # EmbodiedBench: no environment step, ratio 0


def test_parity_empty_plan_ends_without_an_output_error(tmp_path):
    empty = json.dumps({"executable_plan": []})
    s_old, _ = _run(tmp_path, "embrl_v0", Scripted(empty), n=2)
    assert s_old["planner_output_errors"] == 2
    s, recs = _run(tmp_path, "embodiedbench", Scripted(empty), n=2)
    assert s["planner_output_errors"] == 0 and s["empty_plans"] == 2
    assert all(r["planner_steps"] == 1 and r["task_progress"] == 0.0 and r["empty_plan"] == 1 for r in recs)


# ---------------------------------------------------------------------------------------------- 3-4. prompt


def _files(tmp_path):
    if HAVE_EB:
        return load_prompt_files(EB)
    from tests.unit.test_eval import write_prompt_files

    return load_prompt_files(write_prompt_files(tmp_path / "p", examples=[f"Human instruction: ex{i}.\nOutput: {{}}" for i in range(12)]))


def test_parity_in_context_examples_are_in_the_prompt(tmp_path):
    files = _files(tmp_path)
    actions = ["find a Apple", "pick up the Apple"]
    text = eb_prompt(files.system_prompt, actions, files.examples, "Put an apple away.", [], vision=True)
    assert text.count("## Task Execution Example ") == 10 and "## Task Execution Example 9: \n " + files.examples[9] in text
    assert "Task Execution Example" not in eval_prompt("eb_alfred", "Put an apple away.", embodiedbench_space(Scene()))  # v0: none
    if HAVE_EB:
        assert len(files.examples) == 10 and len(files.examples_for("long_horizon")) == 7


def test_parity_prompt_assembly_first_call_and_replanning(tmp_path):
    files = _files(tmp_path)
    actions = ["find a Apple", "pick up the Apple", "put down the object in hand"]
    first = eb_prompt(files.system_prompt, actions, files.examples, "Put an apple away.", [], vision=True)
    head = files.system_prompt.split("{}")[0]
    assert first.startswith(head)  # the benchmark's text, verbatim
    assert "\naction id 0: find a Apple, \naction id 1: pick up the Apple, \naction id 2: put down the object in hand" in first
    assert "## Now the human instruction is: Put an apple away. You are supposed to output in json. You need to describe current " \
           "visual state from the image, output your reasoning steps and plan. At the end, output the action id (0 ~ 2) from the " \
           "available actions to excute." in first
    lang = eb_prompt(files.system_prompt, actions, files.examples, "Put an apple away.", [], vision=False)
    assert "from the image" not in lang and "You need to output your reasoning steps and plan." in lang
    hist = [{"action_id": 0, "action_name": "find a Apple", "env_feedback": "Last action executed successfully."}]
    again = eb_prompt(files.system_prompt, actions, files.examples, "Put an apple away.", hist, vision=True)
    assert "\n\n The action history:\nStep 0, action id 0, find a Apple, env feedback: Last action executed successfully." in again
    assert again.endswith("to achieve the human instruction: 'Put an apple away', you are supposed to output in json. You need to "
                          "describe current visual state from the image, summarize interaction history and environment feedback and "
                          "reason why the last action or plan failed and did not finish the task, output your new plan to achieve the "
                          "goal from current state. At the end, output the excutable plan with action ids(0 ~ 2) from the available actions.")


# ---------------------------------------------------------------------------------------------- 5. parsing


def test_parity_ids_only_plain_json_parsing():
    plan = {"executable_plan": [{"action_id": 1, "action_name": "fly"}, {"action_id": 0, "action_name": "x"}]}
    assert plan_ids(json.dumps(plan), 5) == [1, 0]  # names are ignored
    assert plan_ids("```json\n" + json.dumps(plan) + "\n```", 5) == UNREADABLE  # no fence unwrapping
    assert plan_ids(json.dumps({"executable_plan": [{"action_name": "find a Apple"}]}), 5) == UNREADABLE  # a name never recovers
    assert plan_ids(json.dumps({"executable_plan": [{"action_id": 9}]}), 5) == BAD_FIRST_ID
    assert plan_ids(json.dumps({"executable_plan": [{"action_id": 2}, {"action_id": 9}, {"action_id": 1}]}), 5) == [2]  # cut
    assert plan_ids(json.dumps({"executable_plan": []}), 5) == EMPTY_PLAN
    assert load_config(None, []).eval.max_new_tokens == 2048 and load_config(None, []).eval.protocol == "embodiedbench"


# ---------------------------------------------------------------------------------------------- 6. action ids


def test_parity_per_scene_action_id_order():
    s = Scene()
    for _ in range(11):
        s.add("Cabinet", fixed=True)
    s.add("CounterTop", fixed=True)
    s.add("Apple", fixed=False, parent="CounterTop")
    s.add("Apple", fixed=False, parent="CounterTop")
    env_old = AlfredEnv(s, Goal("pick_and_place_simple", "Apple", parent_target="CounterTop"), "", render=False)
    env_new = AlfredEnv(s, Goal("pick_and_place_simple", "Apple", parent_target="CounterTop"), "", render=False, protocol="embodiedbench")
    new = env_new.action_space.actions[162:]
    assert new[:3] == ["find a Cabinet_10", "find a Cabinet_11", "find a Cabinet_2"]  # sorted as strings
    assert new[10:12] == ["open the Cabinet_10", "close the Cabinet_10"] and new[-1] == "find a Apple_2"
    assert env_old.action_space.actions[162:165] == ["find a Apple_2", "find a Cabinet_2", "open the Cabinet_2"]
    assert len(new) == len(env_old.action_space.actions) - 162


# ---------------------------------------------------------------------------------------------- 7. instance numbering


def _episodes(protocol):
    src = shared_path("data", "alfred", "alfred_valid_seen.jsonl") if HAVE_EB else SUBSET_VALID
    return [build_episode(t.record, t.instruction, protocol=protocol) for t in load_tasks(src, None, [], None)]


def test_parity_instance_numbering_is_independent_of_the_plan():
    def numbered(eps):  # episodes whose expert must name an instance beyond the first (X_k) to reach its objects
        return sum(any(a.rsplit(" ", 1)[-1].rsplit("_", 1)[-1].isdigit() for a in ep.expert_actions) for ep in eps)

    old, new = _episodes("embrl_v0"), _episodes("embodiedbench")
    assert numbered(new) >= 2 * max(1, numbered(old))


def test_parity_no_target_type_distractor_starts_in_the_goal_receptacle():
    def free_start(eps):  # done after the expert's first step, by an object other than the one it went to
        n = 0
        for ep in eps:
            env = ep.make_env(render=False)
            env.step(ep.expert_actions[0])
            went = env.world.ent(ep.expert_actions[0].rsplit(" ", 1)[-1])
            # ALFRED's own data has a few such plans (take the watch from one side table to another): not distractors
            own = ep.goal.object_target in went.type and went.parent and ep.goal.parent_target in env.world.ent(went.parent).type
            n += bool(env.success and not own)
        return n

    assert free_start(_episodes("embodiedbench")) == 0
    if HAVE_EB:
        assert free_start(_episodes("embrl_v0")) >= 1


# ---------------------------------------------------------------------------------------------- 8. bookkeeping


def test_parity_put_down_goes_to_the_last_find_or_drops():
    for protocol, where in (("embrl_v0", "CounterTop"), ("embodiedbench", "Floor")):
        world = _world(protocol)
        world.act("find a Apple")
        world.act("pick up the Apple")  # forgets the found receptacle (EmbodiedBench)
        assert world.act("put down the object in hand") == "Last action executed successfully."
        assert world.ent("Apple").parent == where
    world = _world("embodiedbench")
    world.act("find a Apple")
    world.act("pick up the Apple")
    world.act("find a Fridge")  # find while holding is valid
    world.act("open the Fridge")  # open keeps it
    world.act("put down the object in hand")
    assert world.ent("Apple").parent == "Fridge"


def test_parity_third_failed_put_on_one_receptacle_drops_the_object():
    """thor_connector.py's put_count_dict: every put down on a receptacle counts; from the third, a failed one drops
    the object (the action still fails)."""
    world = _world("embodiedbench")
    world.act("find a Apple")
    world.act("pick up the Apple")
    world.act("find a Fridge")  # closed: every put fails
    for attempt in (1, 2):
        with pytest.raises(InvalidAction) as e:
            world.act("put down the object in hand")
        assert "dropped" not in str(e.value) and world.holding == "Apple", attempt
    with pytest.raises(InvalidAction) as e:
        world.act("put down the object in hand")
    assert str(e.value).endswith("Also try other instances of the receptacle. The robot dropped the object instead.")
    assert world.holding is None and world.ent("Apple").parent == "Floor"
    # the count is per receptacle and per episode: after opening, a put on the Fridge is a fourth attempt that succeeds
    world.act("find a Apple")
    world.act("pick up the Apple")
    world.act("find a Fridge")
    world.act("open the Fridge")
    assert world.act("put down the object in hand") == "Last action executed successfully."
    assert world.ent("Apple").parent == "Fridge" and world.put_counts["Fridge"] == 4


@pytest.mark.parametrize("actions, v0, eb", [
    (["find a Sofa"], "Cannot find Sofa: there is no Sofa", "Cannot find Sofa. This object may not exist in this scene. Try to explore other instances instead."),
    # thor_connector.py 303-309 + EBAlfEnv.py 356-364: a Knife exists, out of sight: where it is, not "Cannot find"
    (["pick up the Knife"], "not near", "Knife is not visible because it is in DiningTable. Go there to pick the object instead."),
    (["find a Apple", "pick up the Apple", "find a Knife", "pick up the Knife"], "already holding", "Robot is currently holding Apple"),
    (["put down the object in hand"], "not holding", "Robot is not holding any object"),
    (["find a Fridge", "open the Fridge", "open the Fridge"], "already open", "Open action failed. The Fridge is already open"),
    (["find a Mug", "pick up the Mug"], "closed receptacle", "Mug is not visible because it is in Cabinet_2. Go there to pick the object instead."),
    (["find a Fridge", "slice the Apple"], "hold a knife", "Slice action failed"),  # no knife asked; out of reach
    (["find a Apple", "pick up the Apple", "find a Fridge", "put down the object in hand"], "closed",
     "Putting the object on Fridge failed. First check whether the receptacle is open or not. Also try other instances of the receptacle"),
])
def test_parity_feedback_strings(actions, v0, eb):
    for protocol, want in (("embrl_v0", v0), ("embodiedbench", eb)):
        world = _world(protocol)
        for a in actions[:-1]:
            world.act(a)
        with pytest.raises(InvalidAction) as err:
            world.act(actions[-1])
        assert (str(err.value) == want) if protocol == "embodiedbench" else (want in str(err.value))


# ---------------------------------------------------------------------------------------------- the expert


def test_parity_expert_solves_the_held_out_trajectories_under_embodiedbench(tmp_path):
    cfg = load_config(None, [f"eval.src={SUBSET_VALID}", f"eval.out={tmp_path}/e", "eval.policy=expert"])
    res = evaluate(cfg)
    assert res["summary"]["base"]["episodes"] == 70 and res["summary"]["base"]["success_rate"] == 1.0


@needs_shared
def test_parity_expert_solves_all_300_eb_alfred_episodes(tmp_path):
    cfg = load_config(None, [f"eval.src={shared_path('data', 'alfred', 'alfred_valid_seen.jsonl')}", f"eval.out={tmp_path}/e",
                             f"eval.splits={os.path.join(EB, 'eb_alfred_splits.json')}", "eval.policy=expert"])
    res = evaluate(cfg)
    assert res["summary"]["all"]["episodes"] == 300 and res["summary"]["all"]["success_rate"] == 1.0


def test_protocol_config_errors_name_the_key(tmp_path):
    from embrl.config import ConfigError

    with pytest.raises(ConfigError, match="eval.protocol"):
        load_config(None, ["eval.protocol=alfred"])
    # a model policy without EmbodiedBench's prompt files stops before any model loads (this path has none)
    cfg = load_config(None, [f"eval.src={SUBSET_VALID}", f"eval.out={tmp_path}/e", f"model.path={tmp_path}/no_model"])
    with pytest.raises(ConfigError, match="eval.prompt_dir"):
        evaluate(cfg)
    cfg = load_config(None, [f"eval.src={SUBSET_VALID}", f"eval.out={tmp_path}/e", f"eval.prompt_dir={tmp_path}"])
    with pytest.raises(ConfigError, match="eb_alfred_system_prompt.txt"):
        evaluate(cfg)


def test_parity_first_id_out_of_range_is_an_invalid_action_without_a_step(tmp_path):
    bad = json.dumps({"executable_plan": [{"action_id": 99999, "action_name": "find a Apple"}]})
    _, old = _run(tmp_path, "embrl_v0", Scripted(bad), n=2)
    _, new = _run(tmp_path, "embodiedbench", Scripted(bad), n=2)
    for o, r in zip(old, new):
        assert o["trajectory"][0]["success"] is False  # v0: the name was tried as an action: one step spent
        assert r["num_invalid_actions"] == 1 and r["planner_output_error"] == 0 and r["task_success"] == 1.0
        assert r["num_steps"] == o["num_steps"] - 1 and r["trajectory"][0]["success"]


# ---------------------------------------------------------------------------------------------- training on the protocol


class _Capture:
    """A model policy that records the prompt of each first call and ends the episode (empty plan)."""

    name = "model"

    def __init__(self):
        self.prompts = {}

    def plan(self, states):
        for st in states:
            msg = json.loads(st.message())
            self.prompts.setdefault(st.episode.uid, msg[0]["content"][-1]["text"])
        return [json.dumps({"executable_plan": []}) for _ in states]


def test_parity_training_rows_are_what_the_evaluation_shows_under_embodiedbench(tmp_path):
    """data.protocol=embodiedbench + data.prompt_dir: SFT rows and eb_alfred RFT prompts are EmbodiedBench's prompt with
    its per-scene ids, character for character the first prompt `embrl eval` sends a text-only model."""
    from embrl.data.rft_dataset import build_rft_samples
    from embrl.data.sft_expert import build_sft_rows
    from tests.unit.test_eval import write_prompt_files

    p = write_prompt_files(tmp_path / "p", examples=[f"Human instruction: ex{i}.\nOutput: {{}}" for i in range(4)])
    with open(SUBSET_VALID) as f:
        lines = [line for line in f if line.strip()][:6]
    src = tmp_path / "six.jsonl"
    src.write_text("".join(lines))
    over = ["data.protocol=embodiedbench", f"data.prompt_dir={p}", "data.n_shot=2", "data.render_observations=false"]
    cfg = load_config(None, over + ["data.sft_replan_rows=1"])
    rows, stats = build_sft_rows(str(src), str(tmp_path / "sft"), cfg, progress=False)
    firsts = {r["task_id"]: r for r in rows if "replan_from" not in r}
    assert len(firsts) >= 5 and stats["replan_rows"] >= 4
    cap = _Capture()
    evaluate(load_config(None, [f"eval.src={src}", f"eval.out={tmp_path}/eval", f"eval.prompt_dir={p}", "eval.n_shot=2"]), policy=cap)
    from embrl.evaluation.tasks import _records

    recs, moved = _records(str(src)), 0
    for uid, row in firsts.items():
        assert row["messages"][0]["content"] == cap.prompts[uid]
        assert row["messages"][0]["content"].count("## Task Execution Example ") == 2
        # the target's ids are EmbodiedBench's for this scene: the eval's env reads them as the expert's actions
        space = build_episode(recs[uid], protocol="embodiedbench").make_env(render=False).action_space
        plan = json.loads(row["messages"][1]["content"])["executable_plan"]
        assert [space.name_of(it["action_id"]) for it in plan] == [it["action_name"] for it in plan], uid
        old = [r for r in build_sft_rows(str(src), str(tmp_path / "v0"), load_config(None, ["data.render_observations=false"]),
                                         progress=False)[0] if r["task_id"] == uid][0]
        moved += json.loads(old["messages"][1]["content"])["executable_plan"] != plan
    assert moved >= 1  # embrl_v0's ids differ from EmbodiedBench's in some of these scenes
    replans = [r for r in rows if "replan_from" in r]
    assert all("\n\n The action history:\nStep 0, action id " in r["messages"][0]["content"] for r in replans)
    rcfg = load_config(None, over + ["data.action_space=eb_alfred", "data.prompt_template=eb_alfred"])
    samples, _ = build_rft_samples(str(src), rcfg, progress=False)
    first_steps = [s for s in samples if s["step"] == 0]
    assert first_steps and all(json.loads(s["message"])[0]["content"][-1]["text"] == cap.prompts[s["task_id"]] for s in first_steps)


def test_training_protocol_config_errors_name_the_key(tmp_path):
    from embrl.config import ConfigError
    from embrl.data.rft_dataset import build_rft_samples, check_inputs
    from tests.unit.test_eval import write_prompt_files

    p = write_prompt_files(tmp_path / "p")
    with pytest.raises(ConfigError, match="'data.prompt_dir'.*'data.protocol'=embodiedbench"):
        load_config(None, [f"data.prompt_dir={p}"])
    with pytest.raises(ConfigError, match="'data.prompt_dir'.*no eb_alfred_system_prompt.txt"):  # the files: when a command starts
        check_inputs(load_config(None, ["data.protocol=embodiedbench", f"data.prompt_dir={tmp_path}"]))
    with pytest.raises(ConfigError, match="data.protocol"):
        load_config(None, ["data.protocol=ebench"])
    cfg = load_config(None, ["data.protocol=embodiedbench", f"data.prompt_dir={p}"])  # prompt_template rft
    with pytest.raises(ConfigError, match="'data.prompt_template'=eb_alfred"):
        build_rft_samples(SUBSET_VALID, cfg, progress=False)

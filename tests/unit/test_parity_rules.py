"""Parity with EmbodiedBench, part 2 (issue 47 items 4-6): EB-ALFRED's remaining rules. Each case is taken from
EmbodiedBench's code at b247936 (file and lines in the test); `embrl_v0` keeps embrl's earlier reading where it differs."""

import glob
import json

import pytest

from embrl.config import load_config
from embrl.eb_prompts import PLAN_SCHEMA, TEXT_PLAN_SCHEMA, eb_prompt, plan_schema
from embrl.envs.alfred_env import Goal, InvalidAction, SymbolicWorld
from embrl.envs.alfred_goals import alfred_goal_conditions
from embrl.envs.alfred_world import eb_word
from embrl.evaluation.policies import ExpertPolicy
from embrl.evaluation.protocol import EpisodeState
from embrl.evaluation.runner import episode_batches, evaluate
from tests.conftest import SUBSET_VALID
from tests.unit.test_env import kitchen

OK = "Last action executed successfully."


def _eb(scene=None, put_counts=None):
    return SymbolicWorld(scene or kitchen(), "embodiedbench", put_counts, scene_id="7")


def _fails(world, action):
    with pytest.raises(InvalidAction) as e:
        world.act(action)
    return str(e.value)


def _put_apple_in_open_fridge(world):
    for a in ("find a Apple", "pick up the Apple", "find a Fridge", "open the Fridge", "put down the object in hand"):
        assert world.act(a) == OK, a


# ------------------------------------------------------------------------------ 4a. the put-down counter


def test_parity_put_counter_is_never_reset_within_a_subset():
    """thor_connector.py 32 (put_count_dict made once), 34-38 (restore_scene resets cur_receptacle only), 95-108 (every
    put on the found receptacle counts; a failed one from the third drops the object); eb_alfred_evaluator.py 49-55 (one
    EBAlfEnv, so one ThorConnector, per subset). Two earlier episodes each put into the Fridge once or twice: the next
    episode's first failed put on it drops the object."""
    shared = {}
    first = _eb(put_counts=shared)
    _put_apple_in_open_fridge(first)  # a successful put counts too
    second = _eb(put_counts=shared)
    _put_apple_in_open_fridge(second)
    assert shared == {"Fridge": 2}
    third = _eb(put_counts=shared)
    for a in ("find a Apple", "pick up the Apple", "find a Fridge"):  # closed this time
        third.act(a)
    msg = _fails(third, "put down the object in hand")
    assert msg.endswith("The robot dropped the object instead.") and third.holding is None and third.ent("Apple").parent == "Floor"
    # a counter of its own (eval.put_count_scope=episode): the first failed put keeps the object in hand
    alone = _eb()
    for a in ("find a Apple", "pick up the Apple", "find a Fridge"):
        alone.act(a)
    assert "dropped" not in _fails(alone, "put down the object in hand") and alone.holding == "Apple"


def test_parity_put_counter_keys_a_multi_instance_receptacle_by_its_object_id():
    """EBAlfEnv.py 303-307: `find a Cabinet` becomes `find a <objectId>` when the scene has two cabinets, and
    cur_receptacle (the counter's key) is then that id: per floor plan, not per name."""
    shared = {}
    world = _eb(put_counts=shared)
    for a in ("find a Apple", "pick up the Apple", "find a Cabinet"):
        world.act(a)
    _fails(world, "put down the object in hand")  # both cabinets closed
    assert shared == {"7|Cabinet": 1}
    other_plan = SymbolicWorld(kitchen(), "embodiedbench", shared, scene_id="8")
    for a in ("find a Apple", "pick up the Apple", "find a Fridge"):
        other_plan.act(a)
    _fails(other_plan, "put down the object in hand")
    assert shared == {"7|Cabinet": 1, "Fridge": 1}


def test_parity_subset_episodes_run_one_at_a_time_per_subset():
    """The evaluator's lockstep batches take one episode of each subset, in the subset's order, so a shared counter
    sees a subset's episodes in EmbodiedBench's order (eb_alfred_evaluator.py 49-55 runs them one by one)."""
    states = [EpisodeState(f"{s}/{i}", s, None, None, None, [], False) for s in ("base", "common_sense") for i in (2, 0, 1)]
    got = [[s.key for s in b] for b in episode_batches(states, 16, sequential=True)]
    assert got == [["base/0", "common_sense/0"], ["base/1", "common_sense/1"], ["base/2", "common_sense/2"]]
    assert [len(b) for b in episode_batches(states, 4, sequential=False)] == [4, 2]


class _CountingExpert(ExpertPolicy):
    """The expert, noting the shared counter's total when each episode plans first."""

    def __init__(self):
        self.seen = {}

    def plan(self, states):
        for st in states:
            self.seen.setdefault(st.key, (id(st.env.world.put_counts), sum(st.env.world.put_counts.values())))
        return super().plan(states)


def test_parity_evaluator_shares_the_counter_over_a_subset(tmp_path):
    """eval.put_count_scope=subset (the default): an episode starts with every put of the subset's earlier episodes
    counted (the expert's puts all succeed, so that is the count of their put actions); =episode: from zero."""
    for scope in ("subset", "episode"):
        policy = _CountingExpert()
        cfg = load_config(None, [f"eval.src={SUBSET_VALID}", f"eval.out={tmp_path}/{scope}", "eval.policy=expert",
                                 f"eval.put_count_scope={scope}", "eval.max_episodes=16", "eval.episode_pick=spread"])
        res = evaluate(cfg, policy=policy)
        assert res["summary"]["base"]["success_rate"] == 1.0, scope  # the expert never fails a put
        recs = sorted(_records(f"{tmp_path}/{scope}"), key=lambda r: r["index"])
        puts = [sum(h["action_name"] == "put down the object in hand" for h in r["trajectory"]) for r in recs]
        starts = [policy.seen[f"base/{r['index']}"][1] for r in recs]
        dicts = {policy.seen[f"base/{r['index']}"][0] for r in recs}
        if scope == "subset":
            assert starts == [sum(puts[:k]) for k in range(len(puts))] and len(dicts) == 1 and sum(puts) >= 10
        else:
            assert starts == [0] * len(recs) and len(dicts) == len(recs)


def _records(out):
    return [json.load(open(p)) for p in sorted(glob.glob(f"{out}/episodes/*/*.json"))]


# ------------------------------------------------------------------------------ 4b. put down retries another instance


def test_parity_put_down_tries_the_found_instance_then_another_of_its_type():
    """thor_connector.py 353-357: `for k in range(2)`, the second round excluding the receptacle just tried; PutObject
    with forceAction=True (412), so the other instance need not be where the robot stands."""
    world = _eb()
    world.ent("Cabinet_2").is_open = True
    for a in ("find a Apple", "pick up the Apple", "find a Cabinet"):  # the first cabinet, closed
        world.act(a)
    assert world.act("put down the object in hand") == OK
    assert world.ent("Apple").parent == "Cabinet_2"
    v0 = SymbolicWorld(kitchen(), "embrl_v0")
    for a in ("find a Apple", "pick up the Apple", "find a Cabinet"):
        v0.act(a)
    with pytest.raises(InvalidAction, match="closed"):
        v0.act("put down the object in hand")


def test_parity_put_down_after_finding_a_missing_object_targets_it():
    """thor_connector.py 78-82: cur_receptacle is set before navigating, so a `find` that fails still names put's
    target; `put` finds no such receptacle and fails (378)."""
    world = _eb()
    for a in ("find a Apple", "pick up the Apple", "find a Fridge", "open the Fridge"):
        world.act(a)
    _fails(world, "find a Sofa")
    msg = _fails(world, "put down the object in hand")
    assert msg == ("Putting the object on Sofa failed. First check whether the receptacle is open or not. "
                   "Also try other instances of the receptacle") and world.holding == "Apple"


# ------------------------------------------------------------------------------ 4c. slices


def test_parity_two_slices_of_one_object_satisfy_a_pick_two_goal():
    """AI2-THOR's SliceObject turns the object into slices, each pickable (its 2.1.0 docs); ALFRED's pick-two goal
    counts min(slices, 2) and the most slices in one receptacle (tasks.py 222-231): one apple fills it."""
    s = kitchen()
    s.entities.pop("Apple_2")
    s.order.remove("Apple_2")  # one apple in the scene
    world = _eb(s)
    goal = Goal("pick_two_obj_and_place", "Apple", parent_target="DiningTable", sliced=True)
    for a in ("find a Apple", "slice the Apple", "pick up the Apple", "find a DiningTable", "put down the object in hand",
              "find a CounterTop", "pick up the Apple", "find a DiningTable", "put down the object in hand"):
        assert world.act(a) == OK, a
    assert alfred_goal_conditions(world, goal) == (4, 4)
    assert [e.parent for e in world.scene.of_type("Apple")] == ["DiningTable", "DiningTable"]


# ------------------------------------------------------------------------------ 4d. feedback names and strings


def test_parity_feedback_names_go_through_capwords():
    """utils.py 109-119 `natural_word_to_ithor_name`: `string.capwords` per word unless the name has a digit; every
    pick/turn on/slice message and a single-instance find/open/close/put name pass through it."""
    assert [eb_word(w) for w in ("CounterTop", "DeskLamp", "Cabinet_2", "CD", "Apple")] == ["Countertop", "Desklamp", "Cabinet_2", "CD", "Apple"]
    world = _eb()
    assert _fails(world, "pick up the CounterTop") == "Cannot find Countertop to pick up. Find the object before picking up it"
    assert _fails(world, "turn on the CounterTop") == "Cannot find Countertop to turn on"  # only toggleable ones are looked up
    assert _fails(world, "find a ButterKnife") == ("Cannot find Butterknife. This object may not exist in this scene. "
                                                  "Try to explore other instances instead.")
    for a in ("find a Apple", "pick up the Apple", "find a DeskLamp"):  # not a receptacle
        world.act(a)
    assert _fails(world, "put down the object in hand").startswith("Putting the object on Desklamp failed.")


@pytest.mark.parametrize("actions, want", [
    # drop(): DropHandObject fails with an empty hand (thor_connector.py 428-444)
    (["drop the object in hand"], "Robot is not holding any object"),
    # open(): the nearest instance at any distance; OpenObject then fails out of reach (446-494)
    (["open the Fridge"], "Open action failed."),
    (["open the DeskLamp"], "Open action failed."),
    (["find a Cabinet", "open the Cabinet", "open the Cabinet"], "Open action failed. The Cabinet is already open"),  # the type: an objectId
    # close(): "Close action failed", ". The X is already closed" when it is (496-521)
    (["close the Fridge"], "Close action failed. The Fridge is already closed"),
    (["find a DeskLamp", "close the DeskLamp"], "Close action failed"),
    # toggles: a toggleable instance out of reach (523-558)
    (["turn on the DeskLamp"], "Turn on action failed"),
    # pick(): one out of sight is reported in its receptacle (303-309; EBAlfEnv.py 344-365 names the receptacle)
    (["find a Fridge", "pick up the Pan"], "Pan is not visible because it is in CounterTop. Go there to pick the object instead."),
    (["find a Apple", "pick up the Apple", "find a Knife", "pick up the Knife"], "Robot is currently holding Apple"),
    (["find a Apple", "pick up the Apple", "pick up the Knife"], "Knife is not visible because it is in DiningTable. Go there to pick the object instead."),
])
def test_parity_failure_strings(actions, want):
    world = _eb()
    for a in actions[:-1]:
        world.act(a)
    assert _fails(world, actions[-1]) == want


def test_parity_find_of_the_held_object_is_valid():
    """nav_obj (thor_connector.py 159-244) teleports next to the object, which is in the robot's hand: it succeeds."""
    world = _eb()
    for a in ("find a Knife", "pick up the Knife"):
        world.act(a)
    assert world.act("find a Knife") == OK and world.place == "DiningTable"
    with pytest.raises(InvalidAction, match="in the robot's hand"):
        v0 = SymbolicWorld(kitchen(), "embrl_v0")
        for a in ("find a Knife", "pick up the Knife", "find a Knife"):
            v0.act(a)


# ------------------------------------------------------------------------------ 4e. the replan prompt


def test_parity_replan_prompt_example_header_has_two_spaces():
    """vlm_planner.py 51 (first call): '## Task Execution Example {i}: '; 76 (a call with history): two spaces."""
    system = "ids 0-{}: {}\n{}"
    first = eb_prompt(system, ["a", "b"], ["ex0", "ex1"], "do it", [], vision=False)
    later = eb_prompt(system, ["a", "b"], ["ex0", "ex1"], "do it", [{"action_id": 0, "action_name": "a", "env_feedback": "ok"}], vision=False)
    assert "## Task Execution Example 0: \n ex0\n\n## Task Execution Example 1: \n ex1" in first
    assert "## Task Execution Example  0: \n ex0\n\n## Task Execution Example  1: \n ex1" in later and "Example 0:" not in later


# ------------------------------------------------------------------------------ 5. slicing needs no knife


def test_parity_slicing_needs_no_knife_under_embodiedbench():
    """thor_connector.py 560-575 sends SliceObject through ThorEnv.step, which passes it to AI2-THOR; the knife check is
    in ALFRED's to_thor_api_exec (thor_env.py 451-455), which llm_skill_interact never calls. embrl_v0 keeps it."""
    world = _eb()
    world.act("find a Apple")
    assert world.act("slice the Apple") == OK and world.ent("Apple").sliced
    v0 = SymbolicWorld(kitchen(), "embrl_v0")
    v0.act("find a Apple")
    with pytest.raises(InvalidAction, match="knife"):
        v0.act("slice the Apple")


# ------------------------------------------------------------------------------ 6. the guided-decoding schema


def test_parity_guided_schema_per_model_kind():
    """generation_guide.py: vlm_generation_guide (4 keys) for a vision model, llm_generation_guide (3, no
    visual_state_description) for a language-only one; remote_model.py 95-110 `_call_local` picks by language_only."""
    assert list(plan_schema(True)["properties"]) == ["visual_state_description", "reasoning_and_reflection", "language_plan", "executable_plan"]
    assert list(plan_schema(False)["properties"]) == ["reasoning_and_reflection", "language_plan", "executable_plan"]
    assert TEXT_PLAN_SCHEMA["required"] == ["reasoning_and_reflection", "language_plan", "executable_plan"]
    assert PLAN_SCHEMA["properties"]["executable_plan"] == TEXT_PLAN_SCHEMA["properties"]["executable_plan"]

"""The symbolic EB-ALFRED: every action's preconditions and effects, every task type's goal check, the expert."""

import json
import os
import random

import pytest

from embrl.envs.alfred_env import AlfredEnv, Goal, InvalidAction, SymbolicWorld, goal_conditions
from embrl.envs.episode import ExpertError, build_episode
from embrl.envs.scene import Scene
from tests.conftest import SUBSET_TRAIN, SUBSET_VALID, shared_path


def kitchen():
    s = Scene()
    for t in ("CounterTop", "Fridge", "Microwave", "Sink", "Faucet", "DiningTable", "Cabinet", "Cabinet", "DeskLamp"):
        s.add(t, fixed=True)
    for t, p in (("Apple", "CounterTop"), ("Apple", "Fridge"), ("Knife", "DiningTable"), ("Pan", "CounterTop"), ("Mug", "Cabinet_2")):
        s.add(t, fixed=False, parent=p)
    return s


def w():
    return SymbolicWorld(kitchen())


def test_find_moves_to_the_place_and_unknown_objects_are_invalid():
    world = w()
    world.act("find a Apple")
    assert world.place == "CounterTop" and world.focus == "Apple"
    world.act("find a Apple_2")
    assert world.place == "Fridge"
    with pytest.raises(InvalidAction, match="no Sofa"):
        world.act("find a Sofa")


def test_pick_up_preconditions():
    world = w()
    with pytest.raises(InvalidAction, match="not near"):
        world.act("pick up the Knife")
    world.act("find a Apple_2")
    with pytest.raises(InvalidAction, match="closed receptacle"):
        world.act("pick up the Apple")
    world.act("open the Fridge")
    world.act("pick up the Apple")
    assert world.holding == "Apple_2"
    world.act("find a Knife")
    with pytest.raises(InvalidAction, match="already holding"):
        world.act("pick up the Knife")
    with pytest.raises(InvalidAction, match="cannot be picked up"):
        world.act("pick up the DiningTable")


def test_put_down_targets_the_found_receptacle_and_needs_it_open():
    world = w()
    with pytest.raises(InvalidAction, match="not holding"):
        world.act("put down the object in hand")
    world.act("find a Apple")
    world.act("pick up the Apple")
    world.act("find a Pan")
    world.act("put down the object in hand")
    assert world.ent("Apple").parent == "Pan"
    world.act("pick up the Apple")
    world.act("find a Cabinet_2")
    with pytest.raises(InvalidAction, match="closed"):
        world.act("put down the object in hand")
    world.act("open the Cabinet_2")
    world.act("put down the object in hand")
    assert world.ent("Apple").parent == "Cabinet_2"


def test_drop_open_close_rules():
    world = w()
    world.act("find a Apple")
    world.act("pick up the Apple")
    world.act("drop the object in hand")
    assert world.holding is None and world.ent("Apple").parent == "Floor"
    with pytest.raises(InvalidAction, match="not near"):
        world.act("open the Fridge")
    world.act("find a Fridge")
    world.act("open the Fridge")
    with pytest.raises(InvalidAction, match="already open"):
        world.act("open the Fridge")
    world.act("close the Fridge")
    with pytest.raises(InvalidAction, match="already closed"):
        world.act("close the Fridge")
    with pytest.raises(InvalidAction, match="cannot be opened"):
        world.act("open the CounterTop")


def test_heat_cool_clean_slice_effects():
    world = w()
    world.act("find a Apple")
    world.act("pick up the Apple")
    world.act("find a Microwave")
    world.act("open the Microwave")
    world.act("put down the object in hand")
    with pytest.raises(InvalidAction, match="open; close it"):
        world.act("turn on the Microwave")
    world.act("close the Microwave")
    world.act("turn on the Microwave")
    assert world.ent("Apple").hot
    with pytest.raises(InvalidAction, match="already turned on"):
        world.act("turn on the Microwave")
    world.act("turn off the Microwave")
    world.act("open the Microwave")
    world.act("pick up the Apple")
    world.act("find a Fridge")
    world.act("open the Fridge")
    world.act("put down the object in hand")
    world.act("close the Fridge")
    assert world.ent("Apple").cold and not world.ent("Apple").hot
    world.act("open the Fridge")
    world.act("pick up the Apple")
    world.act("find a Sink")
    world.act("put down the object in hand")
    world.act("find a Faucet")
    world.act("turn on the Faucet")
    assert world.ent("Apple").clean
    world.act("find a Apple")
    with pytest.raises(InvalidAction, match="knife"):
        world.act("slice the Apple")
    world.act("find a Knife")
    world.act("pick up the Knife")
    with pytest.raises(InvalidAction, match="not near"):
        world.act("slice the Apple")
    world.act("find a Apple")
    world.act("slice the Apple")
    assert world.ent("Apple").sliced
    with pytest.raises(InvalidAction, match="already sliced"):
        world.act("slice the Apple")
    with pytest.raises(InvalidAction, match="not sliceable"):
        world.act("slice the Pan")
    world.act("find a DeskLamp")
    world.act("turn on the DeskLamp")
    assert world.ent("DeskLamp").is_on


@pytest.mark.parametrize("task_type, goal_kw, setup, want", [
    ("pick_and_place_simple", dict(parent_target="DiningTable"), lambda s: setattr(s.entities["Apple"], "parent", "DiningTable"), [True]),
    ("pick_and_place_simple", dict(parent_target="DiningTable", sliced=True), lambda s: setattr(s.entities["Apple"], "parent", "DiningTable"), [False, False]),
    ("pick_two_obj_and_place", dict(parent_target="CounterTop"), lambda s: setattr(s.entities["Apple_2"], "parent", "CounterTop"), [True, True]),
    ("pick_two_obj_and_place", dict(parent_target="CounterTop"), lambda s: None, [True, False]),
    ("pick_and_place_with_movable_recep", dict(parent_target="CounterTop", mrecep_target="Pan"), lambda s: setattr(s.entities["Apple"], "parent", "Pan"), [True, True]),
    ("pick_and_place_with_movable_recep", dict(parent_target="DiningTable", mrecep_target="Pan"), lambda s: setattr(s.entities["Apple"], "parent", "Pan"), [True, False]),
    ("pick_clean_then_place_in_recep", dict(parent_target="CounterTop"), lambda s: setattr(s.entities["Apple"], "clean", True), [True, True]),
    ("pick_heat_then_place_in_recep", dict(parent_target="DiningTable"), lambda s: setattr(s.entities["Apple"], "hot", True), [True, False]),
    ("pick_cool_then_place_in_recep", dict(parent_target="Fridge"), lambda s: setattr(s.entities["Apple_2"], "cold", True), [True, True]),
    ("pick_cool_then_place_in_recep", dict(parent_target="Fridge"), lambda s: None, [False, False]),
    ("look_at_obj_in_light", dict(toggle_target="DeskLamp"), lambda s: setattr(s.entities["DeskLamp"], "is_on", True), [False, True]),
])
def test_goal_conditions_per_task_type(task_type, goal_kw, setup, want):
    world = w()
    setup(world.scene)
    assert goal_conditions(world, Goal(task_type, "Apple", **goal_kw)) == want


def test_env_limits_feedback_and_info():
    env = AlfredEnv(kitchen(), Goal("pick_and_place_simple", "Apple", parent_target="DiningTable"), "put an apple on the table", max_steps=30, max_invalid=3)
    obs = env.reset()
    assert obs["image"].size == (224, 224)
    _, _, done, info = env.step("find a Apple")
    assert info["last_action_success"] == 1.0 and info["env_feedback"] == "Last action executed successfully." and not done
    assert info["action_id"] == env.action_space.id_of("find a Apple") and info["action_description"] == "find a Apple"
    _, _, done, info = env.step(99999)
    assert info["last_action_success"] == 0.0 and "not in the action space" in info["env_feedback"]
    env.step("pick up the Fridge")
    _, _, done, info = env.step("open the CounterTop")
    assert done and info["num_invalid_actions"] == 3 and info["env_step"] == 4
    env.reset()
    for a in ("find a Apple", "pick up the Apple", "find a DiningTable", "put down the object in hand"):
        _, r, done, info = env.step(a)
    assert done and info["task_success"] == 1.0 and info["task_progress"] == 1.0 and r == 1.0


def _expert_rate(path, expert_find="receptacle", protocol="embrl_v0"):
    ok = total = 0
    failures = []
    for line in open(path):
        rec = json.loads(line)
        total += 1
        try:
            ep = build_episode(rec, protocol=protocol, expert_find=expert_find)
        except ExpertError as e:
            failures.append(str(e))
            continue
        env = ep.make_env(max_steps=30, render=False)
        for a in ep.expert_actions:
            _, _, done, info = env.step(a)
            assert info["last_action_success"], (ep.uid, a, info["env_feedback"])
            if done:
                break
        ok += int(env.success)
    return ok / total, failures


def test_expert_succeeds_on_the_shipped_subsets():
    for path in (SUBSET_TRAIN, SUBSET_VALID):
        for find in ("receptacle", "object"):
            rate, _ = _expert_rate(path, find)
            assert rate >= 0.99, (path, find, rate)


def _picked_right_after_finding_another_thing(actions):
    """`find a Desk` then `pick up the AlarmClock` (or `slice the X`) counts; `find a AlarmClock_2` then `pick up the AlarmClock` does not."""
    n = 0
    for prev, act in zip(actions, actions[1:]):
        if prev.startswith("find a ") and act.startswith(("pick up the ", "slice the ")):
            n += prev.split()[-1].split("_")[0] != act.split()[-1]
    return n


def _reaches_goal(ep):
    env = ep.make_env(render=False)
    for act in ep.expert_actions:
        if env.step(act)[2]:
            break
    return env.success


def _parents(ep):
    return {name: (e.parent, e.index) for name, e in ep.scene.entities.items()}


@pytest.mark.parametrize("protocol", ["embrl_v0", "embodiedbench"])
def test_object_finds_go_to_what_the_plan_picks_up_in_the_same_scene(protocol):
    """data.expert_find=object: the expert finds what it picks up or slices by its own name (EmbodiedBench's examples'
    `find a AlarmClock`, not ALFRED's `find a Dresser`); the scene, and every other action, stay the same."""
    changed, via = 0, {"receptacle": 0, "object": 0}
    for line in open(SUBSET_TRAIN):
        rec = json.loads(line)
        a, b = (build_episode(rec, protocol=protocol, expert_find=f) for f in ("receptacle", "object"))
        assert _parents(a) == _parents(b) and a.goal == b.goal, a.uid
        for find, ep in (("receptacle", a), ("object", b)):
            via[find] += _picked_right_after_finding_another_thing(ep.expert_actions)
        changed += a.expert_actions != b.expert_actions
        env = b.make_env(render=False)
        for act in b.expert_actions:
            _, _, done, info = env.step(act)
            assert info["last_action_success"], (b.uid, act)
            if done:
                break
        assert env.success == _reaches_goal(a), b.uid
    assert via["object"] == 0 and via["receptacle"] >= 200, via
    assert changed >= 0.6 * sum(1 for _ in open(SUBSET_TRAIN))
    rec = next(json.loads(line) for line in open(SUBSET_TRAIN) if "AlarmClock-None-DeskLamp-301" in line)
    assert build_episode(rec, expert_find="receptacle").expert_actions[:2] == ["find a Dresser", "pick up the AlarmClock"]
    assert build_episode(rec, expert_find="object").expert_actions[:2] == ["find a AlarmClock", "pick up the AlarmClock"]
    with pytest.raises(ValueError, match="data.expert_find"):
        build_episode(rec, expert_find="location")


@pytest.mark.skipif(not os.path.exists(shared_path("data", "alfred", "alfred_valid_seen.jsonl")), reason="needs ../shared")
def test_expert_succeeds_on_valid_seen():
    rate, failures = _expert_rate(shared_path("data", "alfred", "alfred_valid_seen.jsonl"))
    assert rate >= 0.99 and len(failures) <= 2


def test_random_policy_rarely_succeeds():
    rng = random.Random(0)
    wins = n = 0
    for line in list(open(SUBSET_VALID))[:40]:
        ep = build_episode(json.loads(line))
        env = ep.make_env(render=False)
        done = False
        while not done:
            _, _, done, info = env.step(rng.randrange(len(env.action_space)))
        wins += int(info["task_success"])
        n += 1
    assert wins / n <= 0.05

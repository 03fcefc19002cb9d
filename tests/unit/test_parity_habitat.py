"""Parity with EmbodiedBench's EB-Habitat (issue 47 items 1-3): its prompt, its progress measure and its PDDL rules,
each case taken from EmbodiedBench's code at b247936 (file and lines in the test); `embrl_v0` keeps embrl's earlier
reading where it differs."""

import json
import os

import pytest

from embrl.config import load_config
from embrl.eb_prompts import eb_prompt, load_habitat_prompt_files
from embrl.envs.habitat_env import HabitatEnv
from embrl.envs.habitat_world import (
    CANNOT_PICK_CLOSED,
    Condition,
    HabitatScene,
    HabitatWorld,
    InvalidAction,
    expert_subgoals,
)
from embrl.evaluation.protocol import EpisodeState
from embrl.evaluation.runner import evaluate
from tests.conftest import ROOT
from tests.unit.test_habitat import REAL

FIXTURE = os.path.join(ROOT, "tests", "fixtures", "habitat")
PLAN = ["navigate to the refrigerator", "pick up the apple", "navigate to the table 1", "place at the table 1"]
GOAL = [Condition("on_top", ("apple", "table_1"))]


def _scene():
    return HabitatScene("s", {"apple": "fridge", "bowl": "left_drawer", "cup": "sofa"})


def _world(protocol):
    return HabitatWorld(_scene(), protocol)


# ------------------------------------------------------------------------------ 3. rules


def test_parity_habitat_pick_from_a_closed_fridge_is_valid_from_a_closed_drawer_not():
    """pddl_domain_replica_cad.yaml 190-210: pick needs not_holding, robot_at_obj and, FORALL recep of cab_type,
    NAND(in(obj, recep), closed_cab(recep)); the fridge is fridge_type, so a closed fridge does not stop it."""
    eb, v0 = _world("embodiedbench"), _world("embrl_v0")
    for w in (eb, v0):
        w.act("navigate to the refrigerator")
    assert eb.act("pick up the apple") == "Last action executed successfully and you are holding apple."
    with pytest.raises(InvalidAction, match="closed receptacle"):
        v0.act("pick up the apple")
    eb = _world("embodiedbench")
    eb.act("navigate to the left drawer of the kitchen counter")
    with pytest.raises(InvalidAction) as e:
        eb.act("pick up the bowl")  # cabinet 7 is closed
    assert str(e.value) == CANNOT_PICK_CLOSED


def test_parity_habitat_place_into_a_closed_container_is_valid():
    """pddl_domain_replica_cad.yaml 229-245: place needs holding(obj) and robot_at(recep), nothing about doors."""
    for protocol, ok in (("embodiedbench", True), ("embrl_v0", False)):
        w = _world(protocol)
        w.scene.open_parts["refrigerator"] = True
        w.act("navigate to the refrigerator")
        w.act("pick up the apple")
        w.scene.open_parts["refrigerator"] = False
        if ok:
            assert w.act("place at the refrigerator").endswith("and you are holding nothing.")
            assert w.scene.objects["apple"] == "fridge"
        else:
            with pytest.raises(InvalidAction, match="closed receptacle"):
                w.act("place at the refrigerator")


def test_parity_habitat_navigation_feedback_names_no_held_object():
    """EBHabEnv.py 219-241: after a successful action the held object is named only for pick, 'holding nothing' only
    for place; a navigation gets 'Last action executed successfully.'"""
    eb, v0 = _world("embodiedbench"), _world("embrl_v0")
    for w in (eb, v0):
        w.act("navigate to the sofa")
        w.act("pick up the cup")
    assert eb.act("navigate to the table 1") == "Last action executed successfully."
    assert v0.act("navigate to the table 1") == "Last action executed successfully and you are holding cup."


# ------------------------------------------------------------------------------ 2. progress


def test_parity_habitat_subgoals_from_the_expert_plan():
    """dataset_validator.py 409-470: after each expert action, the tracked predicates (190-248) that hold and did not at
    the start; each non-empty set is a subgoal. The start's not_holding and inside(apple, fridge) never count."""
    goals = expert_subgoals(_scene(), PLAN, {"apple", "table_1"})
    assert [sorted(str(c) for c in g) for g in goals] == [
        ["robot_at(fridge)", "robot_at_obj(apple)"],
        ["holding(apple)", "robot_at(fridge)"],
        ["holding(apple)", "robot_at(table_1)"],
        ["on_top(apple, table_1)", "robot_at(table_1)", "robot_at_obj(apple)"],
    ]


def test_parity_habitat_progress_is_the_share_of_subgoals_ever_reached():
    """measures.py 77-100 TaskProgressMonitor: a subgoal once reached stays reached; EBHabEnv.py 278-279: success
    sets 1.0. embrl_v0 counted the goal predicates holding now."""
    eb = HabitatEnv(_scene(), GOAL, "put the apple on table 1", protocol="embodiedbench", expert_actions=PLAN, relevant={"apple"})
    assert eb.progress == 0.0
    eb.step("navigate to the refrigerator")
    assert eb.progress == 0.25
    eb.step("navigate to the sofa")  # the robot leaves: the subgoal stays reached
    assert eb.progress == 0.25
    for a in PLAN:
        _, _, done, info = eb.step(a)
    assert done and info["task_success"] == 1.0 and info["task_progress"] == 1.0
    not_holding = [Condition("on_top", ("apple", "table_1")), Condition("not_holding")]
    v0 = HabitatEnv(_scene(), not_holding, "x", protocol="embrl_v0")
    eb = HabitatEnv(_scene(), not_holding, "x", protocol="embodiedbench", expert_actions=PLAN)
    assert v0.progress == 0.5 and eb.progress == 0.0  # nothing done yet: v0 credits the empty hand


def test_parity_habitat_random_progress_falls_to_embodiedbenchs_scale(tmp_path):
    """The issue's figure: random's progress was ~0.43 on EmbodiedBench's families under the goal-share reading; under
    the subgoal share it is near zero. On the shipped fixture's families: far below the old reading."""
    got = {}
    for protocol in ("embodiedbench", "embrl_v0"):
        res = evaluate(load_config(None, ["eval.domain=eb_habitat", f"eval.habitat_src={FIXTURE}", f"eval.out={tmp_path / protocol}",
                                          "eval.policy=random", f"eval.protocol={protocol}", "eval.max_episodes=10"]))
        got[protocol] = res["summary"]["all"]["progress_rate"]
    assert got["embodiedbench"] < 0.15 < got["embrl_v0"], got


# ------------------------------------------------------------------------------ 1. the prompt


def test_parity_habitat_prompt_is_embodiedbenchs_assembly(tmp_path):
    """eb_habitat_evaluator.py 7-22, 68: EB-Habitat uses the same VLMPlanner as EB-ALFRED, with habitat_system_prompt
    and habitat_examples.json (vlm_planner.py 47-91 builds each call's text); the first call and a replan."""
    from embrl.envs.habitat_tasks import generate, load_habitat

    files = load_habitat_prompt_files(FIXTURE)
    ep = generate(load_habitat(FIXTURE), "base")[0]  # as the evaluator generates the set
    env = ep.make_env(render=False, protocol="embodiedbench")
    st = EpisodeState("base/0", "base", ep, env, None, [], False, template="eb_habitat", protocol="embodiedbench",
                      prompt_fn=lambda s: eb_prompt(files.system_prompt, s.env.action_space.actions, files.examples_for(s.subset),
                                                    s.episode.instruction, s.history, s.with_image, 10))
    text = json.loads(st.message())[0]["content"][-1]["text"]
    assert text.startswith("## A stand-in for EmbodiedBench's EB-Habitat system prompt")
    assert f"## Now the human instruction is: {ep.instruction.rstrip('.')}." in text
    # through the evaluator: the same text, built for a model policy under the default protocol
    seen = []

    class Model:
        name = "model"

        def plan(self, states):
            seen.extend(json.loads(s.message())[0]["content"][-1]["text"] for s in states)
            return ["{}"] * len(states)

    evaluate(load_config(None, ["eval.domain=eb_habitat", f"eval.habitat_src={FIXTURE}", f"eval.out={tmp_path / 'o'}",
                                "eval.subsets=[base]", "eval.max_episodes=1", "eval.max_invalid_actions=2"]), policy=Model())
    assert seen[0] == text and seen[1] == text  # an unreadable answer adds no history: the same prompt again


# ------------------------------------------------------------------------------ the expert under the new rules


@pytest.mark.skipif(not os.path.isfile(os.path.join(REAL, "instructions.yaml")), reason="needs EmbodiedBench's habitat configs")
def test_parity_habitat_expert_solves_all_300_on_embodiedbenchs_families(tmp_path):
    res = evaluate(load_config(None, ["eval.domain=eb_habitat", f"eval.habitat_src={REAL}", f"eval.out={tmp_path / 'o'}",
                                      "eval.policy=expert"]))
    assert res["episodes"] == 300 and res["summary"]["all"]["success_rate"] == 1.0 and res["summary"]["all"]["progress_rate"] == 1.0

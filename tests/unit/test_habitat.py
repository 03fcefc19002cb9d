"""The symbolic EB-Habitat: validity rules, goal predicates, the generator (determinism, counts, expert plans) and
`embrl eval eval.domain=eb_habitat`. The hand-written families in tests/fixtures/habitat run everywhere; the
EmbodiedBench families run when ../shared holds them."""

import json
import os
import subprocess
import sys

import pytest

from embrl.config import ConfigError, load_config
from embrl.envs import habitat_world as hw
from embrl.envs.habitat_env import HabitatEnv
from embrl.envs.habitat_render import render_habitat, visible
from embrl.envs.habitat_tasks import (
    EVAL_SUBSETS,
    TRAIN,
    HabitatDataError,
    count_table,
    generate,
    load_habitat,
    make_episode,
    subset_sources,
)
from embrl.envs.habitat_world import Condition, HabitatScene
from embrl.evaluation.policies import ExpertPolicy
from embrl.evaluation.runner import evaluate
from tests.conftest import ROOT, shared_path

FIXTURE = os.path.join(ROOT, "tests", "fixtures", "habitat")
# EMBRL_HABITAT_SRC points elsewhere (a worktree whose ../shared is not the shared checkout)
REAL = os.environ.get("EMBRL_HABITAT_SRC") or shared_path("data", "embodiedbench", "habitat")
needs_real = pytest.mark.skipif(not os.path.isfile(os.path.join(REAL, "instructions.yaml")), reason="needs ../shared habitat data")


def _env(objects, goal, open_parts=None, **kw):
    return HabitatEnv(HabitatScene("test", dict(objects), dict(open_parts or {})), goal, "test", render=False, **kw)


def _run(env, actions):
    infos = []
    for a in actions:
        infos.append(env.step(a)[3])
        if env.done:
            break
    return infos


def _reason(info):
    assert info["last_action_success"] == 0.0
    return info["env_feedback"].replace("Last action is invalid. ", "")


# ------------------------------------------------------------------------------------------------- world


def test_habitat_pick_and_place_rules():
    env = _env({"apple": "table_1", "mug": "sofa"}, [Condition("on_top", ("apple", "sofa")), Condition("not_holding")])
    infos = _run(env, ["pick up the apple", "place at the sofa", "navigate to the table 1", "pick up the mug",
                       "pick up the apple", "pick up the mug", "place at the sofa", "navigate to the sofa", "place at the sofa"])
    assert [_reason(i) for i in (infos[0], infos[1], infos[3], infos[5], infos[6])] == [
        hw.CANNOT_PICK_FAR, hw.CANNOT_PLACE_EMPTY, hw.CANNOT_PICK_FAR, hw.CANNOT_PICK_HOLDING, hw.CANNOT_PLACE_FAR]
    assert infos[2]["env_feedback"] == "Last action executed successfully and you are holding nothing."
    assert infos[4]["env_feedback"] == "Last action executed successfully and you are holding apple."
    assert infos[-1]["task_success"] == 1.0 and env.num_invalid == 5 and env.env_step == 9


def test_habitat_open_close_rules_and_closed_receptacles():
    goal = [Condition("inside", ("mug", "fridge")), Condition("closed_fridge", ("refrigerator",))]
    env = _env({"mug": "table_2", "apple": "fridge"}, goal)
    infos = _run(env, [
        "open the refrigerator",  # not near it
        "navigate to the refrigerator push point", "pick up the apple",  # inside the closed fridge
        "close the refrigerator",  # already closed
        "navigate to the table 2", "pick up the mug", "navigate to the refrigerator", "place at the refrigerator",
        "open the refrigerator", "open the refrigerator",  # already open
        "place at the refrigerator", "close the refrigerator"])
    assert [_reason(infos[i]) for i in (0, 2, 3, 7, 9)] == [hw.CANNOT_OPEN, hw.CANNOT_PICK_CLOSED, hw.CANNOT_CLOSE,
                                                             hw.CANNOT_PLACE_CLOSED, hw.CANNOT_OPEN]
    assert infos[8]["env_feedback"] == "Last action executed successfully and now refrigerator is open."
    assert infos[-1]["task_success"] == 1.0 and infos[-1]["env_step"] == 12
    # the drawer behind cabinet 7 is reached from its handle and from the drawer itself; cabinet 5 is elsewhere
    env = _env({"lid": "left_drawer"}, [Condition("holding", ("lid",))])
    infos = _run(env, ["navigate to the cabinet 5", "open the cabinet 7", "navigate to the left drawer of the kitchen counter",
                       "open the cabinet 7", "pick up the lid"])
    assert _reason(infos[1]) == hw.CANNOT_OPEN and infos[3]["last_action_success"] == 1.0 and env.success


def test_habitat_unknown_actions_and_limits():
    env = _env({"apple": "table_1"}, [Condition("on_top", ("apple", "sofa"))])
    info = env.step(999)[3]
    assert "Action id 999 is not in the action space (0 ~ 69)" in info["env_feedback"]
    info = env.step("fly to the moon")[3]
    assert info["action_id"] == -1 and "not in the action space" in info["env_feedback"]
    for _ in range(8):
        _, _, done, info = env.step("place at the sofa")
    assert done and info["num_invalid_actions"] == 10 and info["env_step"] == 10
    env = _env({"apple": "table_1"}, [Condition("on_top", ("apple", "sofa"))])
    for i in range(30):
        _, _, done, info = env.step("navigate to the sofa" if i % 2 else "navigate to the table 1")
    assert done and info["env_step"] == 30 and info["num_invalid_actions"] == 0 and not env.success
    with pytest.raises(RuntimeError):
        env.step(0)


def test_habitat_progress_counts_conditions():
    goal = [Condition("on_top", ("apple", "sofa")), Condition("on_top", ("mug", "sofa")), Condition("not_holding"),
            Condition("opened_fridge", ("refrigerator",))]
    env = _env({"apple": "table_1", "mug": "table_2"}, goal, {"refrigerator": True})
    assert env.progress == 0.5
    progress = [i["task_progress"] for i in _run(env, ["navigate to the table 1", "pick up the apple", "navigate to the sofa",
                                                        "place at the sofa", "navigate to the refrigerator", "close the refrigerator"])]
    assert progress == [0.5, 0.25, 0.25, 0.75, 0.75, 0.5] and not env.success


def test_habitat_view_hides_closed_contents():
    env = HabitatEnv(HabitatScene("v", {"apple": "fridge", "mug": "sofa"}), [Condition("holding", ("apple",))], "x")
    env.step("navigate to the refrigerator")
    assert visible(env.world) == ["refrigerator (closed)"]
    env.step("open the refrigerator")
    assert visible(env.world) == ["refrigerator (open)", "apple (in refrigerator)"]
    img = env.observation()["image"]
    assert img.size == (224, 224)
    env.step("navigate to the sofa")
    assert list(render_habitat(env.world).getdata()) != list(img.getdata())


def test_habitat_bad_scene_and_data_errors(tmp_path):
    with pytest.raises(ValueError, match="object 'apple' lies on unknown receptacle 'roof'"):
        HabitatScene("s", {"apple": "roof"})
    with pytest.raises(HabitatDataError, match="not a directory"):
        load_habitat(str(tmp_path / "none"))
    (tmp_path / "dataset.yaml").write_text(open(os.path.join(FIXTURE, "dataset.yaml")).read())
    (tmp_path / "instructions.yaml").write_text("instructions:\n  f1:\n    lang: {train: [x]}\n")
    with pytest.raises(HabitatDataError, match="instructions.yaml: family 'f1' has no 'goal_expr'"):
        load_habitat(str(tmp_path))


# ------------------------------------------------------------------------------------------------- generator


def _check_family_plans(data, subset, fid, lang_key):
    """The family's expert plan passes; the plan without its last action fails, and so does the plan with its
    first pick moved before any navigation (an invalid action)."""
    ep = make_episode(data, fid, lang_key, subset, 0)
    env = ep.make_env(render=False)
    assert _run(env, ep.expert_actions)[-1]["task_success"] == 1.0
    env = ep.make_env(render=False)
    _run(env, ep.expert_actions[:-1])
    assert not env.success and env.progress < 1.0
    picks = [a for a in ep.expert_actions if a.startswith("pick up")]
    if picks:
        env = ep.make_env(render=False)
        info = _run(env, [picks[0]])[0]
        assert _reason(info) == hw.CANNOT_PICK_FAR


def _all_sources(data):
    return sorted({(s, fid, k) for s in EVAL_SUBSETS + (TRAIN,) for fid, k in subset_sources(data, s)})


def test_habitat_fixture_family_plans_pass_and_fail():
    data = load_habitat(FIXTURE)
    assert data.skipped == {"clear_all": "no solution_template (no expert plan)"}
    sources = _all_sources(data)
    assert {fid for _, fid, _ in sources} == set(data.families)
    for subset, fid, k in sources:
        _check_family_plans(data, subset, fid, k)


def test_habitat_fixture_sets_and_determinism():
    data = load_habitat(FIXTURE)
    sets = {s: generate(data, s, 10, seed=3) for s in EVAL_SUBSETS + (TRAIN,)}
    assert count_table(sets)["complex_instruction"] == {"chill": 5, "pair (distraction)": 5}
    assert count_table(sets)[TRAIN] == {"find_one": 2, "move_one": 6, "shut_fridge": 2}  # by overweight_freq 1:3:1
    for eps in sets.values():
        assert len(eps) == 10 and all("`" not in e.instruction for e in eps)  # every slot filled
    eval_cats, train_cats = set(data.category_groups["all_eval_cats"]), set(data.category_groups["all_train_cats"])
    for ep in sets["base"]:
        assert ep.scene.scene_id in ("v3_sc3_staging", "v3_sc4_staging")
        assert all(v in eval_cats for k, v in ep.bindings.items() if k == "obj")
    for ep in sets[TRAIN]:
        assert ep.scene.scene_id == "v3_sc0_staging" and all(v in train_cats for k, v in ep.bindings.items() if k == "obj")
    for ep in sets["spatial_relationship"]:
        assert ep.bindings["dst"] == "sink" and ep.instruction.endswith("where the dishes are washed.")
    again = generate(data, "long_horizon", 10, seed=3)
    other = generate(data, "long_horizon", 10, seed=4)

    def key(eps):
        return [(e.uid, e.instruction, sorted(e.scene.objects.items()), e.expert_actions) for e in eps]

    assert key(again) == key(sets["long_horizon"]) and key(other) != key(again)


@needs_real
def test_habitat_real_family_plans_pass_and_fail():
    data = load_habitat(REAL)
    assert set(data.skipped) == {"9a1dd6ee", "3ef02c70", "92bcf9b3"}  # no solution_template
    sources = _all_sources(data)
    assert len(sources) == 21  # 6 base, 3 complex_instruction, 1 per other eval set, 8 train
    for subset, fid, k in sources:
        _check_family_plans(data, subset, fid, k)


@needs_real
def test_habitat_real_counts_and_determinism():
    data = load_habitat(REAL)
    sets = {s: generate(data, s) for s in EVAL_SUBSETS}
    table = count_table(sets)
    assert table["base"] == {"42f1b012": 9, "68216d8c": 8, "6e3da8a1": 8, "6e7f4383": 8, "f0917e29": 9, "fd8dd56c": 8}
    assert table["complex_instruction"] == {"5d5460d6": 17, "e75d9d69": 17, "f0917e29 (distraction)": 16}
    assert {s: sum(r.values()) for s, r in table.items()} == {s: 50 for s in EVAL_SUBSETS}
    assert all("`" not in e.instruction for eps in sets.values() for e in eps)  # every slot filled
    # the eval sets' objects are the eval categories, except where a semantic variant names the object
    eval_cats = set(data.category_groups["all_eval_cats"])
    for e in sets["base"] + sets["long_horizon"]:
        assert {e.bindings[slot] for slot in data.families[e.task_type].objects} <= eval_cats
    assert {e.bindings["target_object_name"] for e in sets["visual_appearance"]} == {"plum", "lemon", "banana", "apple"}
    for s in ("base", "visual_appearance"):
        again = generate(data, s)
        assert [(e.instruction, e.scene.objects, e.expert_actions) for e in again] == \
               [(e.instruction, e.scene.objects, e.expert_actions) for e in sets[s]]


# ------------------------------------------------------------------------------------------------- eval


def _cfg(tmp_path, policy, src, subsets=(), name="out"):
    return load_config(None, ["eval.domain=eb_habitat", f"eval.habitat_src={src}", f"eval.policy={policy}",
                              f"eval.out={tmp_path / name}", f"eval.subsets=[{','.join(subsets)}]"])


def test_habitat_config_errors(tmp_path):
    """The habitat configs are `embrl eval`'s input, checked when it starts (launch/inputs.py), not at every load."""
    from embrl.evaluation.runner import check_inputs

    with pytest.raises(ConfigError, match="needs 'eval.habitat_src'"):
        check_inputs(load_config(None, ["eval.domain=eb_habitat"]))
    with pytest.raises(ConfigError, match="'eval.subsets' names 'kitchen'"):
        check_inputs(_cfg(tmp_path, "expert", FIXTURE, ["kitchen"]))
    check_inputs(_cfg(tmp_path, "expert", FIXTURE, ["base"]))
    with pytest.raises(ConfigError, match="eval.domain"):
        load_config(None, ["eval.domain=eb_house"])


def test_habitat_eval_fixture_expert_and_random(tmp_path):
    res = evaluate(_cfg(tmp_path, "expert", FIXTURE))
    assert res["domain"] == "eb_habitat" and res["episodes"] == 300
    assert {s: res["summary"][s]["success_rate"] for s in EVAL_SUBSETS} == {s: 1.0 for s in EVAL_SUBSETS}
    rec = json.load(open(sorted((tmp_path / "out" / "episodes" / "long_horizon").iterdir())[0]))
    assert rec["task_type"] == "tidy_drawer" and rec["num_steps"] == 6 and rec["trajectory"][3]["action_name"] == "open the cabinet 7"
    rnd = evaluate(_cfg(tmp_path, "random", FIXTURE, name="rnd"))
    assert rnd["summary"]["all"]["success_rate"] <= 0.05


@needs_real
def test_habitat_eval_real_expert_all_sets_and_random(tmp_path):
    res = evaluate(_cfg(tmp_path, "expert", REAL, list(EVAL_SUBSETS) + [TRAIN]))
    assert res["episodes"] == 700  # 6 x 50 + 400 train
    assert {s: v["success_rate"] for s, v in res["summary"].items()} == {s: 1.0 for s in list(EVAL_SUBSETS) + [TRAIN, "all"]}
    assert res["summary"]["long_horizon"]["env_steps"] == 12.0
    rnd = evaluate(_cfg(tmp_path, "random", REAL, name="rnd"))
    assert rnd["summary"]["all"]["success_rate"] <= 0.03 and rnd["summary"]["all"]["invalid_action_ratio"] > 0.5


@needs_real
def test_habitat_prompt_has_examples_and_habitat_actions(tmp_path):
    from embrl.evaluation.protocol import EpisodeState
    from embrl.evaluation.tasks import load_habitat_tasks

    eps, examples = load_habitat_tasks(REAL, ["base"], 2, 0)
    assert len(eps) == 2 and len(examples) == 10
    ep = eps[0][2]
    st = EpisodeState("base/0", "base", ep, ep.make_env(), str(tmp_path), examples, True, template="eb_habitat")
    msg = json.loads(st.message())[0]["content"]
    text = msg[-1]["text"]
    assert "action id 69: close the cabinet 4" in text and examples[0][:40] in text
    assert text.count("Human instruction:") == 10 and f"the human instruction is: {ep.instruction}" in text
    assert os.path.isfile(msg[0]["image"])


class _WrongThenExpert:
    """First plan: the expert's first action, an invalid place (nothing held), then an action that must not run;
    then the expert's rest."""

    name = "scripted"

    def plan(self, states):
        out = []
        for st in states:
            if st.planner_steps == 0:
                names = [st.episode.expert_actions[0], "place at the sofa", "close the cabinet 4"]
                plan = [{"action_id": st.env.action_space.id_of(a), "action_name": a} for a in names]
                out.append(json.dumps({"executable_plan": plan}))
            else:
                out += ExpertPolicy().plan([st])
        return out


def test_habitat_replans_after_an_invalid_action(tmp_path):
    res = evaluate(load_config(None, ["eval.domain=eb_habitat", f"eval.habitat_src={FIXTURE}", f"eval.out={tmp_path / 'o'}",
                                      "eval.subsets=[base,visual_appearance]", "eval.max_episodes=4"]), policy=_WrongThenExpert())
    recs = [json.load(open(p)) for d in ("base", "visual_appearance") for p in sorted((tmp_path / "o" / "episodes" / d).iterdir())]
    assert len(recs) == 8 and all(r["task_success"] == 1.0 and r["planner_steps"] == 2 for r in recs)
    for r in recs:
        assert r["num_invalid_actions"] == 1 and r["trajectory"][1]["env_feedback"].endswith(hw.CANNOT_PLACE_EMPTY)
        assert all(h["action_name"] != "close the cabinet 4" for h in r["trajectory"])  # the failed plan's rest is dropped
    # EmbodiedBench's ratio: per episode, then averaged (the protocol both domains share)
    assert res["summary"]["all"]["invalid_action_ratio"] == pytest.approx(sum(1 / r["num_steps"] for r in recs) / len(recs))


def test_habitat_model_policy_asks_with_the_habitat_prompt(tmp_path):
    model = tmp_path / "m"
    subprocess.run([sys.executable, "-m", "launch.cli", "model", "tiny", "--kind", "qwen2", "--out", str(model)], cwd=ROOT,
                   check=True, capture_output=True)
    res = evaluate(load_config(None, ["eval.domain=eb_habitat", f"eval.habitat_src={FIXTURE}", f"eval.out={tmp_path / 'o'}",
                                      f"model.path={model}", "eval.subsets=[long_horizon]", "eval.max_episodes=3",
                                      "eval.max_new_tokens=12", "resources.use_gpu=false", "eval.record_calls=1"]))
    recs = [json.load(open(p)) for p in (tmp_path / "o" / "episodes" / "long_horizon").iterdir()]
    assert res["summary"]["long_horizon"]["episodes"] == len(recs) == 3
    assert all(r["planner_steps"] >= 1 and r["last_output"] for r in recs)
    assert res["summary"]["long_horizon"]["success_rate"] == pytest.approx(sum(r["task_success"] for r in recs) / 3)
    # eval.protocol=embodiedbench (the default): the habitat src's system prompt, EmbodiedBench's assembly (issue 47 item 1)
    first = json.loads(next((tmp_path / "o" / "calls" / "long_horizon").iterdir()).read_text().splitlines()[0])
    text = first["message"][0]["content"][-1]["text"]
    assert text.startswith("## A stand-in for EmbodiedBench's EB-Habitat system prompt") and "(0 ~ 69)" in text
    assert "\naction id 0: navigate to the cabinet 7, \naction id 1:" in text
    assert text.endswith("You need to output your reasoning steps and plan. At the end, output the action id (0 ~ 69) from the "
                         "available actions to excute.")


def test_habitat_generator_same_across_processes():
    code = ("import hashlib, json; from embrl.envs.habitat_tasks import generate, load_habitat; "
            f"d = load_habitat({FIXTURE!r}); "
            "eps = [e for s in ('base', 'train', 'complex_instruction') for e in generate(d, s, 12)]; "
            "print(hashlib.sha256(json.dumps([(e.uid, e.instruction, e.scene.scene_id, sorted(e.scene.objects.items()), "
            "e.expert_actions) for e in eps]).encode()).hexdigest())")
    digests = {subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True,
                              env={**os.environ, "PYTHONHASHSEED": seed}).stdout for seed in ("1", "2")}
    assert len(digests) == 1 and len(digests.pop().strip()) == 64

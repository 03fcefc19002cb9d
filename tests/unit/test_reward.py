"""REWARD_SPEC.md as a table: every rule and edge case, both presets, both curves."""

import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from embrl.plan import parse_label
from embrl.reward import (
    RewardRules,
    call_reward_func,
    load_action_map,
    load_reward_file,
    make_reward_func,
    score_response,
)

AMAP = load_action_map()
PAPER = RewardRules()
RELEASE = RewardRules(format_weights=(0.125, 0.125, 0.25), strip_code_fence=False, single_step_penalty=0.25)
LINEAR = RewardRules(accuracy_curve="linear")
NAME_TO_ID = {v: k for k, v in AMAP.items()}
GOLD = ["goto dresser", "pickup alarmclock", "goto desklamp", "toggle desklamp"]


def plan_json(names, keys=True, ids=None):
    items = [{"action_id": NAME_TO_ID.get(n, 999) if ids is None else ids[i], "action_name": n} for i, n in enumerate(names)]
    obj = {"executable_plan": items}
    if keys:
        obj = {"reasoning_and_reflection": "r", "visual_state_description": "v", "language_plan": "l", **obj}
    return json.dumps(obj)


def test_action_map_is_the_225_action_rft_map():
    assert len(AMAP) == 225 and AMAP[0] == "goto alarmclock" and all(AMAP[i] for i in range(225))


@pytest.mark.parametrize(
    "response, fmt, acc, reason",
    [
        (plan_json(GOLD), 0.5, 1.0, "ok"),
        (plan_json(GOLD[:2]), 0.5, 2 * 3 / 20, "ok"),  # progressive n(n+1)/(k(k+1)) = 6/20
        (plan_json(GOLD[:1] + ["goto bed"] + GOLD[2:]), 0.5, 2 / 20, "ok"),  # stops at the first mismatch
        (plan_json(["goto bed"] + GOLD[1:]), 0.5, 0.0, "ok"),
        (plan_json(GOLD, keys=False), 0.25, 1.0, "missing_keys"),
        ("", 0.0, 0.0, "empty"),
        ("   \n", 0.0, 0.0, "empty"),
        ("not json at all", 0.0, 0.0, "parse_error"),
        ("[1, 2, 3]", 0.0, 0.0, "not_object"),
        ('"a string"', 0.0, 0.0, "not_object"),
        (json.dumps({"reasoning_and_reflection": "", "visual_state_description": "", "language_plan": ""}), 0.0, 0.0, "no_plan"),  # no plan key: no structure either
        (json.dumps({"reasoning_and_reflection": "", "visual_state_description": "", "language_plan": "", "executable_plan": []}), 0.25, 0.0, "no_plan"),
        (json.dumps({"reasoning_and_reflection": "", "visual_state_description": "", "language_plan": "", "executable_plan": "goto dresser"}), 0.25, 0.0, "no_plan"),
    ],
)
def test_paper_rules_table(response, fmt, acc, reason):
    s = score_response(response, GOLD, AMAP, PAPER)
    assert s.format_reward == pytest.approx(fmt) and s.accuracy_reward == pytest.approx(acc) and s.reason == reason
    assert s.reward == pytest.approx(fmt + acc)


def test_assistant_header_end_markers_and_fences():
    body = plan_json(GOLD)
    chat = f"<|im_start|>user\nplan please<|im_end|>\n<|im_start|>assistant\n```json\n{body}\n```<|im_end|><|endoftext|>"
    assert score_response(chat, GOLD, AMAP, PAPER).reward == pytest.approx(1.5)
    # the release does not unwrap fences: the same text does not parse
    assert score_response(chat, GOLD, AMAP, RELEASE).reason == "parse_error"
    # only the text after the LAST assistant header counts
    two = f"<|im_start|>assistant\n{body}<|im_end|><|im_start|>assistant\nnope"
    assert score_response(two, GOLD, AMAP, PAPER).reason == "parse_error"
    # the header is optional here
    assert score_response(body, GOLD, AMAP, PAPER).reward == pytest.approx(1.5)


def test_case_and_white_space_are_normalised():
    names = ["  GoTo Dresser ", "PICKUP alarmclock", "goto desklamp", "toggle DeskLamp\n"]
    s = score_response(plan_json(names, ids=[NAME_TO_ID[g] for g in GOLD]), ["Goto Dresser", " pickup AlarmClock", "goto desklamp", "toggle desklamp"], AMAP, PAPER)
    assert s.format_reward == pytest.approx(0.5) and s.accuracy_reward == pytest.approx(1.0)


def test_valid_and_match_fractions():
    items = [
        {"action_id": NAME_TO_ID["goto dresser"], "action_name": "goto dresser"},  # valid, match
        {"action_id": True, "action_name": "pickup alarmclock"},  # a boolean is not an integer id
        {"action_id": "3", "action_name": "goto baseballbat"},  # a string is not an integer id
        {"action_id": 0, "action_name": "goto bed"},  # valid, id/name disagree
        "goto desklamp",  # not an object
        {"action_id": 9999, "action_name": "goto dresser"},  # valid, id not in the map
    ]
    obj = {"reasoning_and_reflection": "", "visual_state_description": "", "language_plan": "", "executable_plan": items}
    s = score_response(json.dumps(obj), GOLD, AMAP, PAPER)
    assert s.format_reward == pytest.approx(0.25 + 0.125 * 3 / 6 + 0.125 * 1 / 6)
    assert s.reason == "invalid_items"
    # accuracy: item 0 matches, item 1's name matches too (names decide accuracy), item 2 does not
    assert s.accuracy_reward == pytest.approx(2 * 3 / 20)
    r = score_response(json.dumps(obj), GOLD, AMAP, RELEASE)
    assert r.format_reward == pytest.approx(0.125 + 0.125 * 3 / 6 + 0.25 * 1 / 6)


def test_non_object_item_is_a_mismatch_at_its_position():
    obj = {"executable_plan": [{"action_id": 52, "action_name": "goto dresser"}, ["pickup alarmclock"], {"action_name": "goto desklamp"}]}
    s = score_response(json.dumps(obj), GOLD, AMAP, PAPER)
    assert s.matched_prefix == 1 and s.accuracy_reward == pytest.approx(2 / 20)


def test_linear_curve_and_k_zero():
    assert score_response(plan_json(GOLD[:2]), GOLD, AMAP, LINEAR).accuracy_reward == pytest.approx(0.5)
    assert score_response(plan_json(GOLD[:3]), GOLD, AMAP, LINEAR).accuracy_reward == pytest.approx(0.75)
    assert score_response(plan_json(GOLD), [], AMAP, PAPER).accuracy_reward == 0.0


def test_single_step_over_plan_penalty():
    gold = ["put dresser"]
    one = plan_json(["put dresser"])
    more = plan_json(["put dresser", "goto bed"])
    wrong_more = plan_json(["goto bed", "goto dresser"])
    assert score_response(one, gold, AMAP, RELEASE).accuracy_reward == pytest.approx(1.0)
    assert score_response(more, gold, AMAP, RELEASE).accuracy_reward == pytest.approx(0.75)
    assert score_response(wrong_more, gold, AMAP, RELEASE).accuracy_reward == pytest.approx(-0.25)
    assert score_response(more, gold, AMAP, PAPER).accuracy_reward == pytest.approx(1.0)  # paper: p = 0
    assert score_response(more, gold + ["goto bed"], AMAP, RELEASE).accuracy_reward == pytest.approx(1.0)  # k = 2: no penalty


def test_release_preset_on_a_well_formed_output():
    s = score_response(plan_json(GOLD[:3]), GOLD, AMAP, RELEASE)
    assert s.format_reward == pytest.approx(0.5) and s.accuracy_reward == pytest.approx(12 / 20)


def test_labels_as_json_or_python_list_strings():
    assert parse_label('["goto dresser", "pickup alarmclock"]') == ["goto dresser", "pickup alarmclock"]
    assert parse_label("['Goto handtowelholder', 'Pickup handtowel']") == ["Goto handtowelholder", "Pickup handtowel"]
    s = score_response(plan_json(GOLD), str(GOLD), AMAP, PAPER)
    assert s.reward == pytest.approx(1.5)
    with pytest.raises(ValueError, match="label"):
        parse_label("{'a': 1}")
    with pytest.raises(ValueError, match="label"):
        parse_label("goto dresser")


def test_hostile_inputs_never_raise():
    deep = "[" * 100000 + "]" * 100000
    for text in (deep, '{"executable_plan": ' + deep + "}", "\ud800\udfff{", "{" * 5000, "x" * 2_000_000, "\x00\x01", "null", "1e999999"):
        s = score_response(text, GOLD, AMAP, PAPER)
        assert s.reward == 0.0 or s.reason != "ok"


action_names = st.sampled_from(sorted(AMAP.values()))


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=400), st.lists(action_names, max_size=6))
def test_property_any_text_scores_in_range(text, gold):
    for rules in (PAPER, RELEASE, LINEAR):
        s = score_response(text, gold, AMAP, rules)
        assert -0.25 <= s.reward <= 1.5


@settings(max_examples=200, deadline=None)
@given(st.lists(action_names, min_size=1, max_size=8), st.data())
def test_property_perfect_plan_and_monotone_prefix(gold, data):
    assert score_response(plan_json(gold), gold, AMAP, PAPER).reward == pytest.approx(1.5)
    junk = data.draw(st.lists(action_names, max_size=4))
    prev = -1.0
    for n in range(len(gold) + 1):
        pred = gold[:n] + (["__mismatch__"] + junk if n < len(gold) else [])
        acc = score_response(plan_json(pred), gold, AMAP, PAPER).accuracy_reward
        assert acc > prev
        prev = acc


@settings(max_examples=200, deadline=None)
@given(st.recursive(st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=10),
                    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.sampled_from(["executable_plan", "action_id", "action_name", "language_plan", "x"]), c, max_size=4),
                    max_leaves=30),
       st.lists(action_names, max_size=4))
def test_property_arbitrary_json_values(value, gold):
    s = score_response(json.dumps(value), gold, AMAP, RELEASE)
    assert -0.25 <= s.reward <= 1.5


def test_openrlhf_contract_roundtrip(tmp_path):
    fn = make_reward_func(AMAP, PAPER)
    q = ["<|im_start|>user\nx<|im_end|>\n<|im_start|>assistant\n" + plan_json(GOLD), "junk"]
    out = fn(q, ["x", "x"], [GOLD, GOLD])
    assert out["rewards"].tolist() == pytest.approx([1.5, 0.0]) and out["extra_logs"]["format_rewards"].tolist() == pytest.approx([0.5, 0.0])
    f = tmp_path / "my_reward.py"
    f.write_text("import torch\ndef reward_func(queries, prompts, labels):\n    return {'rewards': torch.tensor([float(len(q)) for q in queries])}\n")
    user = load_reward_file(str(f))
    assert call_reward_func(user, ["ab", "abcd"], ["", ""], [[], []])["rewards"] == [2.0, 4.0]
    bad = tmp_path / "bad.py"
    bad.write_text("x = 1\n")
    with pytest.raises(AttributeError, match="reward_func"):
        load_reward_file(str(bad))

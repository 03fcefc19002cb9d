"""Code-fence unwrapping: only an outermost fence, in time linear in the text."""

import json
import time

import pytest

from embrl.plan import extract_text, parse_response

ANSWER = {"reasoning_and_reflection": "r", "visual_state_description": "v", "language_plan": "l",
          "executable_plan": [{"action_id": 0, "action_name": "goto alarmclock"}]}


@pytest.mark.parametrize("n", [2_000, 100_000])
def test_unclosed_fence_with_white_space_is_linear(n):
    # the old lazy regex took 17 s at N = 2,000 and minutes at 4,000
    text = "```" + " " * n + "x"
    t0 = time.perf_counter()
    parsed = parse_response(text)
    assert time.perf_counter() - t0 < 0.05
    assert parsed.reason == "parse_error"


def test_many_fences_are_linear():
    text = "```json\n" * 50_000
    t0 = time.perf_counter()
    extract_text(text)
    assert time.perf_counter() - t0 < 0.05


def test_fenced_answer_is_unwrapped():
    body = json.dumps(ANSWER)
    for text in (f"```json\n{body}\n```", f"```JSON {body}```", f"``` \n{body}\n```", f"Here it is:\n```json\n{body}\n```\n"):
        assert parse_response(text).obj == ANSWER, text


def test_fence_mentioned_inside_a_json_answer_is_not_unwrapped():
    answer = dict(ANSWER, reasoning_and_reflection="I will not wrap this in ```json ... ``` fences")
    text = json.dumps(answer)
    assert extract_text(text) == text
    assert parse_response(text).obj == answer


def test_outermost_fence_keeps_inner_fences():
    answer = dict(ANSWER, language_plan="step 1: ```a``` then ```b```")
    parsed = parse_response("```json\n" + json.dumps(answer) + "\n```")
    assert parsed.reason == "ok" and parsed.obj == answer


def test_unclosed_fence_is_left_alone():
    assert extract_text("```json\n{\"a\": 1}") == "```json\n{\"a\": 1}"
    assert parse_response("```json\n{\"a\": 1}").reason == "parse_error"


def test_fence_off_leaves_the_text():
    body = json.dumps(ANSWER)
    assert parse_response(f"```json\n{body}\n```", strip_code_fence=False).reason == "parse_error"

"""Bad input through the CLIs (score, data alfred, config): one `error: ...` line and exit 2 (bad input or config)
or 3 (a run that cannot start), never a traceback or an exception out of `main`; outputs are never truncated.
Run in-process through launch.cli.main (a subprocess per case would take minutes)."""

import contextlib
import io
import json
import os

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from launch.cli import main
from tests.conftest import SUBSET_TRAIN

PERFECT = json.dumps({"reasoning_and_reflection": "", "visual_state_description": "", "language_plan": "",
                      "executable_plan": [{"action_id": 26, "action_name": "goto dresser"}]})
GOOD_ROW = json.dumps({"response": PERFECT, "label": ["goto dresser"]})
DEEP = "[" * 100_000 + "]" * 100_000
GOOD_TRAJ = open(SUBSET_TRAIN).readline().strip()


def run(*argv):
    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        rc = main(list(argv))
    return rc, out.getvalue(), err.getvalue()


def assert_clean(rc, err, expected):
    assert rc in expected, (rc, err[-2000:])
    assert "Traceback" not in err
    if rc != 0:
        last = err.strip().splitlines()[-1]
        assert last.startswith("error: ") and len(last) < 2000, err[-2000:]


def _score(tmp_path, content, *extra, out=None):
    inp = tmp_path / "in.jsonl"
    if isinstance(content, bytes):
        inp.write_bytes(content)
    else:
        inp.write_text(content, encoding="utf-8")
    out = out or tmp_path / "out.jsonl"
    rc, stdout, err = run("score", "--input", str(inp), "--out", str(out), *extra)
    rows = [json.loads(x) for x in out.read_text(encoding="utf-8").splitlines()] if os.path.isfile(out) else None
    return rc, err, rows


# ------------------------------------------------------------------------------------------------ score

def test_score_directory_as_input_or_out(tmp_path):
    rc, _, err = run("score", "--input", str(tmp_path), "--out", str(tmp_path / "o.jsonl"))
    assert_clean(rc, err, {2})
    assert str(tmp_path) in err and "directory" in err
    rc, err, _ = _score(tmp_path, GOOD_ROW + "\n", out=tmp_path)
    assert_clean(rc, err, {2})
    assert "--out" in err and "directory" in err


def test_score_out_in_a_missing_directory(tmp_path):
    rc, err, _ = _score(tmp_path, GOOD_ROW + "\n", out=tmp_path / "no" / "o.jsonl")
    assert_clean(rc, err, {2})
    assert "its directory does not exist" in err


def test_score_missing_input_is_exit_3(tmp_path):
    rc, _, err = run("score", "--input", str(tmp_path / "nope.jsonl"), "--out", str(tmp_path / "o.jsonl"))
    assert_clean(rc, err, {3})


@pytest.mark.parametrize("lines, reason", [
    ([DEEP], "nested too deeply"),
    ([json.dumps({"response": "x", "label": DEEP})], "label is nested too deeply"),
    ([], "0 bad rows"),
    (["", "   "], "0 bad rows"),
    (["{broken", "[1, 2]", json.dumps({"response": 5, "label": []})], "3 bad rows"),
])
def test_score_exits_2_when_nothing_is_scored(tmp_path, lines, reason):
    rc, err, rows = _score(tmp_path, "\n".join(lines) + "\n")
    assert_clean(rc, err, {2})
    assert reason in err and "no row of" in err and rows == []


def test_score_deep_rows_are_reported_and_the_rest_scored(tmp_path):
    rc, err, rows = _score(tmp_path, "\n".join([DEEP, GOOD_ROW, json.dumps({"response": "x", "label": DEEP})]) + "\n")
    assert_clean(rc, err, {0})
    assert "in.jsonl:1: not JSON (nested too deeply)" in err and "in.jsonl:3: field 'label': label is nested too deeply" in err
    assert [r["reward"] for r in rows] == [1.5]


def test_lone_surrogate_never_truncates_the_output(tmp_path):
    lone = '{"response": "\\ud800 and more", "label": ["goto dresser"]}'
    rc, err, rows = _score(tmp_path, "\n".join([GOOD_ROW, lone, GOOD_ROW]) + "\n")
    assert_clean(rc, err, {0})
    assert len(rows) == 3 and rows[1]["response"] == "\ud800 and more" and rows[1]["reason"] == "parse_error"
    assert [r["reward"] for r in rows] == [1.5, 0.0, 1.5]


def test_non_utf8_rows_are_reported(tmp_path):
    content = GOOD_ROW.encode() + b"\n" + b'{"response": "\xff\xfe", "label": []}\n'
    rc, err, rows = _score(tmp_path, content)
    assert_clean(rc, err, {0})
    assert "in.jsonl:2: not UTF-8 (byte 0xff at offset 14)" in err and len(rows) == 1
    rc, err, rows = _score(tmp_path, b"\xff\xff\n")
    assert_clean(rc, err, {2})
    assert "not UTF-8" in err and rows == []


@pytest.mark.parametrize("body, needle", [
    ("def reward_func(q, p, l):\n    raise RuntimeError('boom')\n", "RuntimeError: boom"),
    ("def reward_func(q, p, l):\n    return {'rewards': [1.0]}\n", "returned 1 rewards for 2 queries"),
    ("def reward_func(q, p, l):\n    return [0.0, 1.0]\n", "must return a dict"),
    ("def reward_func(q, p, l)\n    pass\n", "cannot be loaded: SyntaxError"),
    ("import no_such_module_xyz\n", "cannot be loaded: ModuleNotFoundError"),
    ("x = 1\n", "defines no callable reward_func"),
])
def test_bad_reward_file(tmp_path, body, needle):
    f = tmp_path / "r.py"
    f.write_text(body)
    inp, out = tmp_path / "in.jsonl", tmp_path / "out.jsonl"
    inp.write_text(GOOD_ROW + "\n" + GOOD_ROW + "\n")
    out.write_text("previous\n")
    rc, _, err = run("score", "--input", str(inp), "--out", str(out), f"reward.reward_file={f}")
    assert_clean(rc, err, {2})
    assert str(f) in err and needle in err
    assert out.read_text() == "previous\n"  # left as it was, not truncated


@pytest.mark.parametrize("content", ["{not json", "[1, 2]", '{"a": "goto x"}', '{"0": 5}', DEEP])
def test_action_map_that_is_not_an_id_to_name_object(tmp_path, content):
    amap = tmp_path / "map.json"
    amap.write_text(content)
    rc, err, _ = _score(tmp_path, GOOD_ROW + "\n", f"reward.action_map={amap}")
    assert_clean(rc, err, {2})
    assert "reward.action_map" in err and str(amap) in err


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(st.characters(codec=None), max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12)
row_values = st.fixed_dictionaries({}, optional={"response": json_values | st.just(PERFECT), "label": json_values,
                                                 "group": json_values, "prompt": json_values})
lines = st.one_of(row_values.map(lambda r: json.dumps(r)), st.binary(max_size=40), st.text(max_size=40).map(str.encode))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(lines, max_size=6))
def test_score_fuzz(tmp_path, generated):
    content = b"\n".join(x.encode("utf-8", "surrogatepass") if isinstance(x, str) else x for x in generated) + b"\n"
    rc, err, rows = _score(tmp_path, content)
    assert_clean(rc, err, {0, 2})
    assert rows is not None and (rc == 0) == (len(rows) > 0)
    for r in rows:
        assert {"reward", "format_reward", "accuracy_reward", "reason"} <= set(r)


def test_score_output_rows_stay_one_line_whatever_line_breaks_a_field_holds(tmp_path):
    # found by test_score_fuzz: a label '\x85' (NEL) was written raw, and str.splitlines() split the row in two
    row = {"response": '{"executable_plan": [{"action_id": 26, "action_name": "goto dresser"}]}', "label": "\x85"}
    rc, err, rows = _score(tmp_path, json.dumps(row, ensure_ascii=False).encode("utf-8") + b"\n")
    assert_clean(rc, err, {0, 2}) and rows is not None
    assert len((tmp_path / "out.jsonl").read_text(encoding="utf-8").splitlines()) == 1


# ------------------------------------------------------------------------------------------- data alfred

def _alfred(tmp_path, content, *extra, render=False):
    src = tmp_path / "src.jsonl"
    if isinstance(content, bytes):
        src.write_bytes(content)
    else:
        src.write_text(content, encoding="utf-8")
    out = tmp_path / "ds"
    rc, stdout, err = run("data", "alfred", "--src", str(src), "--out", str(out), f"data.render_observations={render}", *extra)
    return rc, stdout, err


def _with(**fields):
    rec = json.loads(GOOD_TRAJ)
    rec.update(fields)
    return json.dumps(rec)


@pytest.mark.parametrize("content, needle", [
    ("", "no trajectory"),
    ("\n\n", "no trajectory"),
    (json.dumps([json.loads(GOOD_TRAJ)]), "row is not a JSON object (it is a list)"),
    (json.dumps(json.loads(GOOD_TRAJ), indent=2), "broken JSON"),
    (DEEP, "JSON nested too deeply"),
    (_with(anns="walk"), "field 'anns' must be a list, got a string"),
    (_with(high_pddl=5), "field 'high_pddl' must be a list, got a number"),
    (_with(task_type=["x"]), "field 'task_type' must be a string, got a list"),
    (_with(trial=7), "field 'trial' must be a string"),
    (_with(scene="FloorPlan1"), "field 'scene' must be a JSON object"),
    (_with(high_pddl=[{"discrete_action": []}]), "high_pddl[0] has no discrete_action.action"),
    (_with(high_pddl=[{"discrete_action": {"action": ["GotoLocation"], "args": []}}]), "high_pddl[0].discrete_action needs"),
    (_with(high_pddl=[{"discrete_action": {"action": "GotoLocation", "args": [3]}}]), "high_pddl[0].discrete_action needs"),
    (_with(anns=[5, None]), "field 'anns' must be a list of JSON objects"),
    (_with(scene={"objects": "x"}), "field 'scene.objects' must map"),
    (_with(pddl_params={"object_target": [1]}), "field 'pddl_params' must map"),
    (_with(task_desc="\ud800").replace('"task_desc": "\\ud800"', '"x": "\\ud800"'), "lone surrogate"),
    (b'{"task_type": "\xff"}\n', "not UTF-8 (byte 0xff"),
])
def test_data_alfred_bad_files(tmp_path, content, needle):
    rc, _, err = _alfred(tmp_path, content)
    assert_clean(rc, err, {2})
    assert needle in err and "src.jsonl" in err


def test_data_alfred_reports_bad_rows_and_converts_the_rest(tmp_path):
    content = b"\n".join([b"\xff\xfe", DEEP.encode(), _with(anns="x").encode(), GOOD_TRAJ.encode()]) + b"\n"
    rc, stdout, err = _alfred(tmp_path, content, "data.max_samples=4")
    assert_clean(rc, err, {0})
    stats = json.loads(stdout[stdout.index("{"):])
    assert stats["trajectories_read"] == 1 and stats["samples"] == 4
    report = json.load(open(tmp_path / "ds" / "stats.json"))["errors"]
    assert [e.split(": ", 1)[0].rsplit(":", 1)[1] for e in report] == ["1", "2", "3"]


def test_data_alfred_paths(tmp_path):
    rc, _, err = run("data", "alfred", "--src", str(tmp_path), "--out", str(tmp_path / "ds"))
    assert_clean(rc, err, {3})
    assert "no traj_data.json" in err
    (tmp_path / "file").write_text("x")
    rc, _, err = run("data", "alfred", "--src", SUBSET_TRAIN, "--out", str(tmp_path / "file"), "data.max_samples=2",
                     "data.render_observations=false")
    assert_clean(rc, err, {2})
    assert str(tmp_path / "file") in err


trajectory_fields = st.fixed_dictionaries({}, optional={k: json_values for k in (
    "task_type", "task_dir", "trial", "high_pddl", "anns", "scene", "pddl_params", "plan", "split", "images")})


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(trajectory_fields.map(json.dumps) | st.binary(max_size=30), min_size=1, max_size=3))
def test_data_alfred_fuzz(tmp_path, generated):
    content = b"\n".join(x.encode("utf-8", "surrogatepass") if isinstance(x, str) else x for x in generated) + b"\n"
    rc, _, err = _alfred(tmp_path, content)
    assert_clean(rc, err, {0, 2})


def _mutated(fields):
    rec = json.loads(GOOD_TRAJ)
    rec.update(fields)
    return json.dumps(rec)


# the real trajectory with some fields replaced: deeper into conversion, rendering and the SFT episode builder
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(trajectory_fields, st.booleans())
def test_data_alfred_and_sft_expert_fuzz_on_a_real_trajectory(tmp_path, fields, render):
    content = _mutated(fields)
    rc, _, err = _alfred(tmp_path, content, "data.max_samples=2", render=render)
    assert_clean(rc, err, {0, 2})
    rc, _, err = run("data", "sft-expert", "--src", str(tmp_path / "src.jsonl"), "--out", str(tmp_path / "sft"),
                     f"data.render_observations={render}")
    assert_clean(rc, err, {0, 2})


@pytest.mark.parametrize("content, needle", [("", "no trajectory"), (_with(scene={"objects": "x"}), "scene.objects"),
                                             (_with(high_pddl=[]), "no SFT row"), (b"\xff\n", "not UTF-8")])
def test_sft_expert_bad_files(tmp_path, content, needle):
    src = tmp_path / "src.jsonl"
    src.write_bytes(content if isinstance(content, bytes) else content.encode("utf-8"))
    rc, _, err = run("data", "sft-expert", "--src", str(src), "--out", str(tmp_path / "sft"))
    assert_clean(rc, err, {2})
    assert needle in err


# ------------------------------------------------------------------------------------------------ config

@pytest.mark.parametrize("argv", [
    ["model.path=${nope}"], ["learner.learning_rate=nan"], ["filter.lowr=0.2"], ["just-a-word"], ["rollout.top_k=abc"],
    ["reward.format_weights=[1,2"], ["model={a: 1}"],
])
def test_config_show_bad_overrides(argv):
    rc, _, err = run("config", "show", *argv)
    assert_clean(rc, err, {2})


@pytest.mark.parametrize("content", [b"- a\n- b\n", b"model: [1, 2\n", b"\xff\xfe\x00", b"base: missing.yaml\n",
                                     b"learner:\n  learning_rate: .nan\n", b"model:\n  path: ${nope}\n"])
def test_config_show_bad_files(tmp_path, content):
    f = tmp_path / "c.yaml"
    f.write_bytes(content)
    rc, _, err = run("config", "show", "--config", str(f))
    assert_clean(rc, err, {2})
    rc, _, err = run("config", "show", "--config", str(tmp_path))
    assert_clean(rc, err, {2})


from embrl.config import RANGES  # noqa: E402

numbers = st.one_of(st.floats(), st.integers(min_value=-10**6, max_value=10**6),
                    st.sampled_from(["nan", "inf", "-inf", "1e309", "[]", "[nan]", "null", "abc", "${nope}"]))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(sorted(RANGES)), numbers), min_size=1, max_size=3))
def test_config_fuzz(pairs):
    rc, _, err = run("config", "show", *[f"{k}={v}" for k, v in pairs])
    assert_clean(rc, err, {0, 2})


# ------------------------------------------------------------------------------------------------- device

@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="the machine has CUDA")
@pytest.mark.parametrize("argv", [["eval", "eval.policy=model", f"eval.src={SUBSET_TRAIN}"], ["sft"]])
def test_use_gpu_without_cuda_names_the_key(tmp_path, argv):
    rc, _, err = run(*argv, f"model.path={tmp_path}", f"eval.out={tmp_path}/eval", f"sft.output_dir={tmp_path}/sft")
    assert_clean(rc, err, {2})
    assert "resources.use_gpu" in err and "no CUDA device" in err
    assert not os.path.exists(tmp_path / "eval") and not os.path.exists(tmp_path / "sft")

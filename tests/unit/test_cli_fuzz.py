"""Bad input through the CLIs (score, data alfred, config): one `error: ...` line and exit 2 (bad input or config)
or 3 (a run that cannot start), never a traceback or an exception out of `main`; outputs are never truncated.
Run in-process through launch.cli.main (a subprocess per case would take minutes)."""

import json
import os

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from launch.cli import main
from tests.cli_run import assert_clean, run
from tests.conftest import SUBSET_TRAIN

PERFECT = json.dumps({"reasoning_and_reflection": "", "visual_state_description": "", "language_plan": "",
                      "executable_plan": [{"action_id": 26, "action_name": "goto dresser"}]})
GOOD_ROW = json.dumps({"response": PERFECT, "label": ["goto dresser"]})
DEEP = "[" * 100_000 + "]" * 100_000
GOOD_TRAJ = open(SUBSET_TRAIN).readline().strip()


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


# ------------------------------------------------------------------------ interrupts and files outside the output
# An interrupt lands at a generated point of the run (a KeyboardInterrupt raised at the N-th line executed in embrl/
# or launch/, which is where SIGINT, or SIGTERM through the CLI's handler, would land): the command exits 130 with one
# `error:` line, the previous output is byte for byte what it was, nothing is left beside it, and no file outside
# the output changed.

import hashlib  # noqa: E402
import sys  # noqa: E402

from tests.conftest import ROOT  # noqa: E402

_OURS = (os.path.join(ROOT, "embrl") + os.sep, os.path.join(ROOT, "launch") + os.sep)


class _InterruptAt:
    def __init__(self, at):
        self.at, self.lines, self.fired = at, 0, False

    def __call__(self, frame, event, arg):
        # main's own frame holds the handlers: an interrupt is caught once the frame is inside its `try`
        if self.fired or not frame.f_code.co_filename.startswith(_OURS) or frame.f_code is main.__code__:
            return None
        return self._line

    def _line(self, frame, event, arg):
        if event == "line" and not self.fired:
            self.lines += 1
            if self.lines == self.at:
                self.fired = True  # once: the cleanup that follows runs uninterrupted, as after one Ctrl-C
                raise KeyboardInterrupt
        return self._line


def _run_interrupted(at, *argv):
    tracer = _InterruptAt(at)
    sys.settrace(tracer)
    try:
        rc, out, err = run(*argv)
    finally:
        sys.settrace(None)
    return rc, err, tracer


def _tree(path):
    """Every file under path (or path itself), by relative name: its bytes' digest; links by their target."""
    out = {}
    if os.path.isfile(path):
        return {".": hashlib.sha256(open(path, "rb").read()).hexdigest()}
    for d, dirs, files in os.walk(path):
        for name in files + [x for x in dirs if os.path.islink(os.path.join(d, x))]:
            full = os.path.join(d, name)
            rel = os.path.relpath(full, path)
            out[rel] = "link:" + os.readlink(full) if os.path.islink(full) else hashlib.sha256(open(full, "rb").read()).hexdigest()
    return out


def _outside(tmp_path, out):
    tree = _tree(str(tmp_path))
    name = os.path.relpath(out, tmp_path)
    return {k: v for k, v in tree.items() if k != name and not k.startswith(name + os.sep)}


def _commands(tmp_path):
    """command name -> (argv of a first run, argv of a second run into the same output, the output path)"""
    inp = tmp_path / "in.jsonl"
    # forty rows: writing them spans a few hundred of the run's last lines, where near_the_end interrupts fall
    inp.write_text("\n".join([GOOD_ROW, json.dumps({"response": "not a plan", "label": ["goto dresser"]})] * 20) + "\n")
    src = tmp_path / "src.jsonl"
    src.write_text("\n".join(open(SUBSET_TRAIN).read().splitlines()[:3]) + "\n")
    ds, sft, scored = tmp_path / "ds", tmp_path / "sft", tmp_path / "scored.jsonl"
    alfred = ["data", "alfred", "--src", str(src), "--out", str(ds), "data.render_observations=false"]
    expert = ["data", "sft-expert", "--src", str(src), "--out", str(sft), "data.render_observations=false"]
    return {
        "score": (["score", "--input", str(inp), "--out", str(scored)],
                  ["score", "--input", str(inp), "--out", str(scored), "reward.format_weights=[0.25,0.125,0.0]"], scored),
        "data alfred": (alfred + ["data.max_samples=2"], alfred + ["data.max_samples=3"], ds),
        "data sft-expert": (expert, expert + ["data.sft_step_rows=1"], sft),
    }


@pytest.mark.parametrize("command", ["score", "data alfred", "data sft-expert"])
@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(where=st.floats(0.0, 1.0), near_the_end=st.booleans())
def test_an_interrupt_anywhere_leaves_the_previous_output_or_the_new_one(tmp_path_factory, command, where, near_the_end):
    tmp_path = tmp_path_factory.mktemp("int")
    first, second, out = _commands(tmp_path)[command]
    assert_clean(run(*first)[0], "", {0})
    rc, err, tracer = _run_interrupted(10**9, *second)  # uninterrupted: the complete output, and its length in lines
    assert_clean(rc, err, {0}) and not tracer.fired
    complete, counted = _tree(str(out)), tracer.lines
    assert counted > 50
    rc, _, err = run(*first)  # the previous output, back in place
    assert_clean(rc, err, {0})
    before, outside = _tree(str(out)), _outside(tmp_path, out)
    assert before != complete  # the two runs write different outputs: the test tells them apart
    # half the points fall in the last 300 lines, where outputs are written and swapped in
    at = counted - int(where * min(counted - 1, 300)) if near_the_end else max(1, int(where * counted))
    rc, err, tracer = _run_interrupted(at, *second)
    assert tracer.fired
    assert_clean(rc, err, {130})
    assert "interrupted" in err.strip().splitlines()[-1]
    after = _tree(str(out))
    assert after in (before, complete), "the interrupted run left a partial output"
    assert _outside(tmp_path, out) == outside, "the interrupted run changed or left files outside its output"


metric_rows = st.fixed_dictionaries({}, optional={
    "step": st.integers(-5, 10**12) | json_values, "train/reward": st.floats(allow_nan=False) | json_values,
    "train/format_rewards": st.floats(allow_nan=False), "train/accuracy_rewards_original": json_values,
    "train/response_length": st.integers(0, 5000)})


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(metric_rows.map(json.dumps) | st.binary(max_size=30).map(lambda b: b.decode("latin-1")), max_size=6),
       st.one_of(st.none(), json_values.map(json.dumps)))
def test_plot_fuzz(tmp_path_factory, generated, reference):
    tmp = tmp_path_factory.mktemp("plot")
    (tmp / "run").mkdir()
    (tmp / "run" / "metrics.jsonl").write_text("\n".join(generated) + "\n", encoding="utf-8", errors="surrogatepass")
    argv = ["plot", "--logdir", tmp / "run", "--out", tmp / "curves.png"]
    if reference is not None:
        (tmp / "ref.json").write_text(reference)
        argv += ["--reference", tmp / "ref.json"]
    rc, _, err = run(*argv)
    assert_clean(rc, err, {0, 2})
    assert (rc == 0) == os.path.isfile(tmp / "curves.png")
    assert sorted(os.listdir(tmp)) == sorted(["run", *(["ref.json"] if reference is not None else []),
                                              *(["curves.png"] if rc == 0 else [])])  # no temporary left beside it


# ------------------------------------------------------------------------ every command, generated overrides
# Each command with generated values for numeric and choice keys, set up to stop before anything heavy (a model
# that is not there, a closed port): a config error exits 2 before anything starts, anything else 3; one `error:`
# line; no file appears or changes anywhere but the command's own output directory.

from embrl.config import CHOICES  # noqa: E402

choice_values = st.one_of(st.sampled_from(sorted({v for vs in CHOICES.values() for v in vs})),
                          st.text(st.characters(codec="utf-8"), max_size=12).filter(lambda t: "\n" not in t))


def _closed_port():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("command", ["train", "dry-run", "submit", "eval", "sft"])
@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(pairs=st.lists(st.one_of(st.tuples(st.sampled_from(sorted(RANGES)), numbers),
                                st.tuples(st.sampled_from(sorted(CHOICES)), choice_values)), max_size=3))
def test_every_command_fuzz_overrides(tmp_path_factory, command, pairs):
    tmp = tmp_path_factory.mktemp("cmd")
    out = tmp / "out"
    fixed = [f"model.path={tmp}/no-model", "model.build_tiny_if_missing=false", "resources.use_gpu=false",
             f"logging.output_dir={out}", f"eval.out={out}", f"sft.output_dir={out}", f"sft.dataset={tmp}/no-rows",
             f"data.dataset_dir={tmp}/no-data", "data.build_if_missing=false", f"checkpoint.save_dir={out}/ckpt"]
    argv = {"train": ["train"], "dry-run": ["dry-run"], "eval": ["eval", "eval.policy=model", f"eval.src={SUBSET_TRAIN}"],
            "sft": ["sft"], "submit": ["submit", "--address", f"http://127.0.0.1:{_closed_port()}", "--config",
                                       "configs/dry_run.yaml"]}[command]
    before = _outside(tmp, out)
    rc, _, err = run(*argv, *fixed, *[f"{k}={v}" for k, v in pairs])
    # an evaluation switched to a policy that needs no model (expert, random) runs to its end
    modelless = command == "eval" and dict(pairs).get("eval.policy", "model") in ("expert", "random")
    assert_clean(rc, err, {0, 2, 3} if modelless else {2, 3})
    assert _outside(tmp, out) == before

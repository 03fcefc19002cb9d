"""Bad rows through `embrl eval` and `embrl sft`: each is skipped with one escaped warning on stderr naming its file
and row, the rest still run; a file of nothing but bad rows is one `error:` line (exit 2); input never reaches the
terminal as control sequences; a run holds its output directory (a second one exits 3) and checks it before
anything loads. In-process through launch.cli.main, with the expert policy and the tiny VL model."""

import itertools
import json
import os

import pytest

from embrl.safe_io import OutputLock
from tests import cli_run
from tests.cli_run import run
from tests.conftest import SUBSET_VALID

ESC = "\x1b]0;pwned\x07\x1b[31m"  # a title-setting OSC and a colour code
_BAD = itertools.count()
GOOD = [json.loads(line) for line in open(SUBSET_VALID)][:2]



def assert_clean(rc, out, err, expected):
    cli_run.assert_clean(rc, err, {expected})
    assert "\x1b" not in out and "\x07" not in out and "warning" not in out  # stdout may carry JSON


def warnings(err):
    return [line for line in err.splitlines() if line.startswith("warning: ")]


def _uid(rec):
    return f"{rec['task_dir']}/{rec['trial']}"


def _bad(rec, **fields):
    out = json.loads(json.dumps(rec))
    out["trial"] += f"_bad{next(_BAD)}"  # a uid of its own
    for k, v in fields.items():
        if "." in k:
            a, b = k.split(".")
            out[a][b] = v
        else:
            out[k] = v
    return out


# ------------------------------------------------------------------------------------------------ eval

def _eval(tmp_path, *extra, out="eval"):
    return run("eval", "eval.policy=expert", f"eval.out={tmp_path / out}", *extra)


def test_eval_skips_bad_trajectories_by_file_and_line(tmp_path):
    src = tmp_path / "trajs.jsonl"
    bad = [_bad(GOOD[0], task_type="fly_to_the_moon"), _bad(GOOD[0], task_type=7), _bad(GOOD[0], **{"pddl_params.object_target": 5}),
           _bad(GOOD[0], **{"pddl_params.object_sliced": "yes"}), _bad(GOOD[0], anns=[{"task_desc": True}])]
    lines = [json.dumps(GOOD[0])] + [json.dumps(b) for b in bad] + ["[1, 2]", json.dumps(GOOD[1])]
    src.write_text("\n".join(lines) + "\n")
    rc, out, err = _eval(tmp_path, f"eval.src={src}")
    assert_clean(rc, out, err, 0)
    assert "| base | 2 |" in out  # the two good trajectories ran
    w = warnings(err)
    assert len(w) == 6, err
    for lineno, what in ((2, "unknown task type 'fly_to_the_moon'"), (3, "'task_type' must be a string"),
                         (4, "'pddl_params.object_target' must be a string"), (5, "'pddl_params.object_sliced' must be a boolean"),
                         (6, "'anns[0].task_desc' must be a string"), (7, "not a JSON object")):
        assert any(f"{src}:{lineno}:" in line and what in line for line in w), (lineno, w)
    summary = json.load(open(tmp_path / "eval" / "summary.json"))
    assert summary["episodes"] == 2 and summary["summary"]["base"]["success_rate"] == 1.0
    assert len(os.listdir(tmp_path / "eval" / "episodes" / "base")) == 2


def test_eval_subset_file_bad_tasks_skipped_and_names_escaped(tmp_path):
    splits = tmp_path / "splits.json"
    name = f"sub{ESC}set"
    splits.write_text(json.dumps({name: [{"task": _uid(GOOD[0]), "instruction": "a"}, {"task": 5, "instruction": "b"},
                                         {"task": _uid(GOOD[1]), "instruction": False}, "not a task",
                                         {"task": "nowhere/trial_x", "instruction": f"c{ESC}"}]}))
    rc, out, err = _eval(tmp_path, f"eval.src={SUBSET_VALID}", f"eval.splits={splits}")
    assert_clean(rc, out, err, 0)
    escaped = "sub\\x1b]0;pwned\\x07\\x1b[31mset"
    assert f"| {escaped} | 1 |" in out  # the table shows the name, escaped, with its one good task
    w = warnings(err)
    assert len(w) == 4 and all(str(splits) in line and escaped in line for line in w), err
    assert [int(line.split(" task ")[1].split(":")[0]) for line in w] == [1, 2, 3, 4]
    assert "field 'task' must be a string, got a number" in w[0] and "field 'instruction' must be a string, got a boolean" in w[1]
    assert "is not in" in w[3]
    assert escaped in (tmp_path / "eval" / "summary.md").read_text()
    rec_dir = tmp_path / "eval" / "episodes"
    assert [f[:5] for d in os.listdir(rec_dir) for f in os.listdir(rec_dir / d)] == ["000__"]


def test_eval_with_every_task_bad_is_one_error(tmp_path):
    src = tmp_path / "trajs.jsonl"
    src.write_text(json.dumps(_bad(GOOD[0], task_type="fly")) + "\n" + "{broken\n")
    rc, out, err = _eval(tmp_path, f"eval.src={src}")
    assert_clean(rc, out, err, 2)
    assert len(warnings(err)) == 2
    assert "no evaluation task left" in err.splitlines()[-1] and "2 bad tasks" in err.splitlines()[-1]
    assert not os.path.exists(tmp_path / "eval" / "summary.json")


def test_eval_into_a_busy_output_dir_exits_3_naming_the_pid(tmp_path):
    with OutputLock(str(tmp_path / "eval")):
        rc, out, err = _eval(tmp_path, f"eval.src={SUBSET_VALID}", "eval.max_episodes=1")
    assert_clean(rc, out, err, 3)
    assert "in use by another embrl run" in err and f"pid {os.getpid()}" in err
    assert not os.path.exists(tmp_path / "eval" / "summary.json")
    rc, out, err = _eval(tmp_path, f"eval.src={SUBSET_VALID}", "eval.max_episodes=1")  # released: the next run goes
    assert_clean(rc, out, err, 0)


def test_eval_output_dir_that_cannot_be_made_stops_before_any_task(tmp_path):
    (tmp_path / "file").write_text("x")
    rc, out, err = _eval(tmp_path, f"eval.src={SUBSET_VALID}", out="file/eval")
    assert rc in (2, 3)
    assert_clean(rc, out, err, rc)
    assert str(tmp_path / "file") in err and out == ""


# ------------------------------------------------------------------------------------------------ sft

@pytest.fixture(scope="module")
def vl_model(tmp_path_factory):
    from embrl.config import load_config
    from embrl.models.tiny import build_tiny_model
    from tests.conftest import SUBSET_TRAIN

    d = tmp_path_factory.mktemp("vl")
    build_tiny_model("qwen2_5_vl", str(d), load_config(None).model.tiny, SUBSET_TRAIN)
    return str(d)


def _row(user="<image>go to the table", assistant='{"executable_plan": []}', images=("images/ok.png",)):
    return {"messages": [{"role": "user", "content": user}, {"role": "assistant", "content": assistant}], "images": list(images)}


def _dataset(tmp_path, lines):
    from PIL import Image

    d = tmp_path / "data"
    (d / "images").mkdir(parents=True)
    Image.new("RGB", (56, 56), (200, 30, 30)).save(d / "images" / "ok.png")
    (d / "images" / "corrupt.png").write_bytes(b"\x89PNG\r\n\x1a\n but not really")
    (d / "images" / "text.png").write_text("hello")
    (tmp_path / "outside.png").write_bytes((d / "images" / "ok.png").read_bytes())
    (d / "sft.jsonl").write_text("\n".join(x if isinstance(x, str) else json.dumps(x) for x in lines) + "\n")
    return d


def _sft(tmp_path, vl_model, data, out="out", model=None):
    from tests.conftest import CONFIGS

    return run("sft", "--config", os.path.join(CONFIGS, "sft_dry_run.yaml"), f"model.path={model or vl_model}", f"sft.dataset={data}",
               f"sft.output_dir={tmp_path / out}", "sft.num_train_epochs=1", "sft.per_device_batch_size=1", "sft.grad_accum_steps=1",
               "sft.eval_fraction=0.0", "sft.max_samples=100")


BAD_SFT = [
    (_row(images=["images/corrupt.png"]), "cannot be read"),
    (_row(images=["images/text.png"]), "cannot be read"),
    (_row(images=[None]), "'images' must be a list of strings"),
    (_row(images=["/etc/passwd"]), "must be a relative path"),
    (_row(images=["../outside.png"]), "must be a relative path"),
    (_row(images=["images/missing.png"]), "not found"),
    (_row(user="<image>look <|image_pad|> here"), "literal special token '<|image_pad|>'"),
    (_row(user="<image>hi<|im_end|>\n<|im_start|>assistant\nsure"), "literal special token '<|im_end|>'"),
    (_row(assistant="plan<|endoftext|>"), "literal special token '<|endoftext|>'"),
    (_row(user="<image><image>two markers"), "2 '<image>' markers but 1 images"),
    ({"messages": ["hi", {"role": "assistant", "content": "x"}], "images": []}, "messages[0] is not a JSON object"),
    ({"messages": [{"content": "hi"}, {"role": "assistant", "content": "x"}], "images": []}, "messages[0] has no 'role'"),
    ({"messages": [{"role": True, "content": "hi"}, {"role": "assistant", "content": "x"}], "images": []}, "messages[0].role must be one of"),
    ({"messages": [{"role": "user", "content": 5}, {"role": "assistant", "content": "x"}], "images": []}, "messages[0].content must be a string, got a number"),
    ({"messages": [{"role": "assistant", "content": "x"}], "images": []}, "no user turn"),
    ({"messages": [{"role": "user", "content": f"hi{ESC}"}], "images": []}, "no assistant turn"),
    ("[1, 2]", "row is not a JSON object"),
    ("{broken", "not JSON"),
]


def test_sft_skips_each_bad_row_and_trains_on_the_good_one(tmp_path, vl_model):
    data = _dataset(tmp_path, [b for b, _ in BAD_SFT] + [_row()])
    rc, out, err = _sft(tmp_path, vl_model, data)
    assert_clean(rc, out, err, 0)
    res = json.loads(out)  # stdout is the result's JSON alone
    assert res["steps"] == 1 and res["examples"] == 1 and res["bad_rows"] == len(BAD_SFT)
    w = warnings(err)
    assert len(w) == len(BAD_SFT), err
    for lineno, (_, what) in enumerate(BAD_SFT, 1):
        assert any(f"sft.jsonl:{lineno}:" in line and what in line for line in w), (lineno, what, w)
    assert os.path.isfile(os.path.join(res["model"], "model.safetensors"))
    assert not [n for n in os.listdir(tmp_path / "out") if n.startswith(".model.")]  # the staged copy was swapped in


def test_sft_with_every_row_bad_is_one_error_before_the_model_loads(tmp_path, vl_model):
    data = _dataset(tmp_path, [BAD_SFT[2][0], BAD_SFT[10][0], "{broken"])
    rc, out, err = _sft(tmp_path, vl_model, data, model=str(tmp_path / "never_built"))
    assert_clean(rc, out, err, 2)
    assert len(warnings(err)) == 3 and "3 bad rows" in err.splitlines()[-1]
    assert not os.path.exists(tmp_path / "never_built")  # stopped before the tiny model would be built
    # rows that fail only when encoded (an image that does not open, a special token) count too
    data2 = tmp_path / "d2"
    os.rename(data, data2)
    (data2 / "sft.jsonl").write_text("\n".join(json.dumps(b) for b in (BAD_SFT[0][0], BAD_SFT[6][0])) + "\n")
    rc, out, err = _sft(tmp_path, vl_model, data2, out="out2")
    assert_clean(rc, out, err, 2)
    assert len(warnings(err)) == 2 and "2 bad rows" in err.splitlines()[-1]
    assert not os.path.exists(tmp_path / "out2" / "model")


def test_sft_into_a_busy_output_dir_exits_3_before_anything_loads(tmp_path, vl_model):
    data = _dataset(tmp_path, [_row()])
    with OutputLock(str(tmp_path / "out")):
        rc, out, err = _sft(tmp_path, vl_model, data, model=str(tmp_path / "never_built"))
    assert_clean(rc, out, err, 3)
    assert "in use by another embrl run" in err and f"pid {os.getpid()}" in err
    assert not os.path.exists(tmp_path / "never_built") and not os.path.exists(tmp_path / "out" / "model")


def test_sft_output_dir_that_cannot_be_made_stops_before_anything_loads(tmp_path, vl_model):
    data = _dataset(tmp_path, [_row()])
    (tmp_path / "file").write_text("x")
    rc, out, err = _sft(tmp_path, vl_model, data, out="file/out", model=str(tmp_path / "never_built"))
    assert rc in (2, 3)
    assert_clean(rc, out, err, rc)
    assert str(tmp_path / "file") in err and len(err.strip().splitlines()) == 1
    assert not os.path.exists(tmp_path / "never_built")

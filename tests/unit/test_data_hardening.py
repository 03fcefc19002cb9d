"""The dataset builders (`embrl data alfred`, `embrl data sft-expert`) against hostile inputs and interrupted runs:
the output is built beside --out and swapped in whole (a link planted in the old output is discarded, never written
through; an interrupt or a full disk leaves the previous output byte for byte), paths from rows stay under their
root, bad rows are skipped with an escaped warning on stderr (stdout carries only the JSON), and a row over a size
limit is refused by name."""

import errno
import json
import os

import pytest

from tests.cli_run import assert_clean, run
from tests.conftest import SUBSET_TRAIN

LINES = [line.strip() for line in open(SUBSET_TRAIN) if line.strip()]
NO_RENDER = "data.render_observations=false"




def _src(tmp_path, rows, name="src.jsonl"):
    src = tmp_path / name
    src.write_text("".join((r if isinstance(r, str) else json.dumps(r)) + "\n" for r in rows), encoding="utf-8")
    return src


def _row(i=0, **fields):
    rec = json.loads(LINES[i])
    rec.update(fields)
    return rec


def _alfred(src, out, *extra):
    return run("data", "alfred", "--src", str(src), "--out", str(out), *extra)


def _sft(src, out, *extra):
    return run("data", "sft-expert", "--src", str(src), "--out", str(out), *extra)


def _snapshot(root):
    """Every file under root (links not followed) -> its bytes, or the link's target."""
    snap = {}
    for d, dirs, files in os.walk(root):
        for f in files + [x for x in dirs if os.path.islink(os.path.join(d, x))]:
            p = os.path.join(d, f)
            snap[os.path.relpath(p, root)] = ("link", os.readlink(p)) if os.path.islink(p) else open(p, "rb").read()
    return snap


def _leftovers(parent):
    return [n for n in os.listdir(parent) if ".tmp-" in n or ".old-" in n]


# ------------------------------------------------------------------------------ planted links, staged output

def test_links_planted_in_data_alfreds_output_are_discarded_and_their_targets_untouched(tmp_path):
    src = _src(tmp_path, LINES[:2])
    outside = tmp_path / "outside"
    (outside / "hf").mkdir(parents=True)
    (outside / "hf" / "mine.txt").write_text("mine")
    for name in ("stats.json", "train.parquet", "image.png"):
        (outside / name).write_text(f"keep {name}")
    out = tmp_path / "ds"
    (out / "images").mkdir(parents=True)
    os.symlink(outside / "stats.json", out / "stats.json")
    os.symlink(outside / "train.parquet", out / "train.parquet")
    os.symlink(outside / "hf", out / "hf")
    # the name the first rendered image gets, and a name a naive builder would reuse because it exists
    trial = json.loads(LINES[0])["trial"]
    os.symlink(outside / "image.png", out / "images" / f"000001_{trial}_0.png")
    os.symlink(outside / "image.png", out / "images" / f"{trial}_0.png")
    before = _snapshot(outside)
    rc, stdout, err = _alfred(src, out, "data.max_samples=3", "data.render_observations=true")
    assert_clean(rc, err, {0})
    assert _snapshot(outside) == before
    assert not [p for p, v in _snapshot(out).items() if isinstance(v, tuple)]  # no link survives
    stats = json.loads((out / "stats.json").read_text())
    assert stats["samples"] == 3 and json.loads(stdout)["samples"] == 3
    assert (out / "hf").is_dir() and not (out / "hf").is_symlink()
    from datasets import load_from_disk

    ds = load_from_disk(str(out / "hf"))
    images = ds["image"]
    assert len(images) == 3 and all(os.path.isfile(p) and os.path.getsize(p) > 100 for p in images)
    assert all(os.path.dirname(p) == str(out / "images") for p in images)
    assert _leftovers(tmp_path) == []


def test_links_planted_in_sft_experts_output_are_discarded_and_their_targets_untouched(tmp_path):
    src = _src(tmp_path, LINES[:2])
    outside = tmp_path / "outside"
    (outside / "images").mkdir(parents=True)
    (outside / "images" / "mine.png").write_text("mine")
    (outside / "sft.jsonl").write_text("keep")
    (outside / "stats.json").write_text("keep")
    out = tmp_path / "sft"
    out.mkdir()
    for name in ("sft.jsonl", "stats.json", "images"):
        os.symlink(outside / name, out / name)
    before = _snapshot(outside)
    rc, stdout, err = _sft(src, out, "data.sft_replan_rows=1")
    assert_clean(rc, err, {0})
    assert _snapshot(outside) == before
    assert not [p for p, v in _snapshot(out).items() if isinstance(v, tuple)]
    rows = [json.loads(x) for x in (out / "sft.jsonl").read_text().splitlines()]
    assert len(rows) == json.loads(stdout)["rows"] >= 4  # a first-plan row and a replan row per trajectory at least
    images = [im for r in rows for im in r["images"]]
    assert len(set(images)) == len(rows) and all((out / im).is_file() and (out / im).stat().st_size > 100 for im in images)
    assert sorted(os.listdir(out / "images")) == sorted(os.path.basename(im) for im in images)
    assert _leftovers(tmp_path) == []


@pytest.mark.parametrize("target, exc, code", [
    ("datasets.Dataset.to_parquet", KeyboardInterrupt(), 130),  # after hf/ is written into the staged dir
    ("embrl.data.rft_dataset.rft_prompt", KeyboardInterrupt(), 130),  # mid-way through the samples
    ("embrl.data.rft_dataset.save_image", OSError(errno.ENOSPC, "No space left on device"), 3),  # a full disk
])
def test_an_interrupt_or_a_full_disk_leaves_the_previous_dataset_byte_for_byte(tmp_path, monkeypatch, target, exc, code):
    src = _src(tmp_path, LINES[:2])
    out = tmp_path / "ds"
    rc, _, err = _alfred(src, out, "data.max_samples=3", "data.render_observations=true")
    assert_clean(rc, err, {0})
    before = _snapshot(out)
    assert {"stats.json", "train.parquet"} <= set(before) and any(p.startswith("images") for p in before)

    def boom(*a, **k):
        raise exc

    monkeypatch.setattr(target, boom)
    rc, stdout, err = _alfred(src, out, "data.max_samples=2", "data.render_observations=true")
    assert_clean(rc, err, {code})
    assert stdout == ""
    assert _snapshot(out) == before
    assert _leftovers(tmp_path) == []


def test_an_interrupted_sft_expert_leaves_the_previous_rows(tmp_path, monkeypatch):
    out = tmp_path / "sft"
    assert_clean(*_sft(_src(tmp_path, LINES[:2]), out)[::2], {0})
    before = _snapshot(out)
    import embrl.data.sft_expert as sft_expert

    real, calls = sft_expert.expert_target, []

    def interrupted_on_the_second(*a, **k):  # the first trajectory's image is written by then
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(sft_expert, "expert_target", interrupted_on_the_second)
    rc, stdout, err = _sft(_src(tmp_path, LINES[2:4], "other.jsonl"), out)
    assert_clean(rc, err, {130})
    assert stdout == "" and len(calls) == 2
    assert _snapshot(out) == before and _leftovers(tmp_path) == []


def test_a_rerun_keeps_no_stale_image_and_renders_every_image_afresh(tmp_path):
    src = _src(tmp_path, LINES[:1])
    out = tmp_path / "ds"
    assert _alfred(src, out, "data.max_samples=2", "data.render_observations=true")[0] == 0
    first = sorted(os.listdir(out / "images"))
    assert len(first) >= 2
    (out / "images" / "stale.png").write_bytes(b"old")
    (out / "images" / first[0]).write_bytes(b"")  # what a full disk would have left
    assert _alfred(src, out, "data.max_samples=2", "data.render_observations=true")[0] == 0
    assert sorted(os.listdir(out / "images")) == first
    assert all((out / "images" / n).stat().st_size > 100 for n in first)


# ------------------------------------------------------------------------------ paths from rows

def _tree(root, rec, task_id=None, images=None, task_dir=None):
    """One trajectory in ALFRED's own layout, <root>/train/<task_dir>/<trial>/traj_data.json."""
    n = len(rec["high_pddl"])
    traj = {"task_id": task_id if task_id is not None else rec["trial"], "task_type": rec["task_type"], "pddl_params": rec["pddl_params"],
            "turk_annotations": {"anns": rec["anns"]}, "plan": {"high_pddl": rec["high_pddl"], "low_actions": []},
            "scene": {"floor_plan": rec["scene"]["floor_plan"], "scene_num": rec["scene"]["scene_num"]},
            "images": images if images is not None else [{"high_idx": h, "image_name": f"{h:09d}.png"} for h in range(n)]}
    d = root / "train" / (task_dir or rec["task_dir"]) / rec["trial"]
    d.mkdir(parents=True)
    (d / "traj_data.json").write_text(json.dumps(traj))
    return d / "traj_data.json"


def test_absolute_and_parent_paths_in_image_names_and_task_ids_are_refused_by_row_and_the_rest_built(tmp_path):
    recs = [json.loads(x) for x in LINES[:4]]
    tree = tmp_path / "tree"
    good = _tree(tree, recs[0])
    bad_id = _tree(tree, recs[1], task_id="../../../../secret")
    bad_abs = _tree(tree, recs[2], images=[{"high_idx": 0, "image_name": str(tmp_path / "secret.jpg")}])
    bad_up = _tree(tree, recs[3], images=[{"high_idx": 0, "image_name": "../../../../../secret.jpg"}])
    (tmp_path / "secret.jpg").write_bytes(b"secret")
    frames = tmp_path / "frames" / "train" / recs[0]["task_dir"] / recs[0]["trial"] / "raw_images"
    frames.mkdir(parents=True)
    for h in range(len(recs[0]["high_pddl"])):
        (frames / f"{h:09d}.jpg").write_bytes(b"jpg")
    out = tmp_path / "ds"
    rc, stdout, err = _alfred(tree / "train", out, "--images-root", str(tmp_path / "frames"), NO_RENDER)
    assert_clean(rc, err, {0})
    stats = json.loads(stdout)
    assert stats["trajectories_read"] == 1 and stats["bad_rows"] == 3 and stats["images"] == {"frames": stats["samples"]}
    warnings = [x for x in err.splitlines() if x.startswith("warning: ")]
    assert any(str(bad_id) in w and "field 'task_id'" in w for w in warnings)
    assert any(str(bad_abs) in w and "field 'images[0].image_name'" in w for w in warnings)
    assert any(str(bad_up) in w and "field 'images[0].image_name'" in w for w in warnings)
    assert str(good) not in err
    from datasets import load_from_disk

    images = load_from_disk(str(out / "hf"))["image"]
    assert images and all(p.startswith(str(tmp_path / "frames") + os.sep) for p in images)


def test_step_image_refuses_a_path_out_of_images_root_whatever_built_the_trajectory(tmp_path):
    from embrl.data.alfred import Trajectory, step_image
    from embrl.errors import InputError

    traj = Trajectory("d", "../../x", "pick_and_place_simple", {}, [], [], {}, split="train",
                      images=[{"high_idx": 0, "image_name": "0.png"}], source="src:3")
    with pytest.raises(InputError, match="src:3"):
        step_image(traj, 0, str(tmp_path))


@pytest.mark.parametrize("fields", [{"trial": "trial_same", "task_id": "trial_same"}, {"trial": "", "task_id": ""}],
                         ids=["same trial", "no trial"])
def test_two_trajectories_with_one_trial_get_their_own_images(tmp_path, fields):
    # the same trial in two task folders, or none at all: each trajectory's images are its own scene's, as when it
    # is built alone (a builder that names images by trial gives the second the first one's files)
    from datasets import load_from_disk

    def images_by_step(src, out):
        rc, _, err = _alfred(src, out, "data.render_observations=true")
        assert_clean(rc, err, {0})
        ds = load_from_disk(str(out / "hf"))
        assert len(set(ds["id"])) == len(ds)  # row ids seed the engines' requests: never shared by two rows
        return {(t, n): open(p, "rb").read() for t, n, p in zip(ds["task_id"], ds["step"], ds["image"])}, ds["image"]

    alone = {}
    for i in (0, 1):
        alone.update(images_by_step(_src(tmp_path, [_row(i, **fields)], f"alone{i}.jsonl"), tmp_path / f"alone{i}")[0])
    src = _src(tmp_path, [_row(0, **fields), _row(1, **fields)])
    both, paths = images_by_step(src, tmp_path / "ds")
    assert both == alone and len(set(paths)) == len(paths)
    assert len(set(alone.values())) > len(alone) // 2  # the two scenes do differ: the comparison can fail

    def sft_images(src, out):
        rc, _, err = _sft(src, out, "data.sft_step_rows=2")
        assert_clean(rc, err, {0})
        rows = [json.loads(x) for x in (out / "sft.jsonl").read_text().splitlines()]
        assert len({r["images"][0] for r in rows}) == len(rows)  # every row its own observation file
        return {(r["task_id"], r.get("step_from")): (out / r["images"][0]).read_bytes() for r in rows}

    alone = {}
    for i in (0, 1):
        alone.update(sft_images(tmp_path / f"alone{i}.jsonl", tmp_path / f"sft{i}"))
    assert sft_images(src, tmp_path / "sft") == alone and len(alone) == 6
    assert len(set(alone.values())) > len(alone) // 2


# ------------------------------------------------------------------------------ bad rows, limits, escapes

ESC = "\x1b]0;pwned\x07"


def _bad_rows():
    long_plan = _row(0)["high_pddl"][:1] * 1001
    return [
        _row(0, trial=7),                                   # 1: an int for a string
        _row(0, task_type=True),                            # 2: a bool for a string
        _row(0, task_type="make_coffee"),                   # 3: an unknown task type
        _row(0, task_type=ESC),                             # 4: a task type holding a terminal title sequence
        _row(0, high_pddl=[{"discrete_action": {"action": ESC, "args": ["x"]}}]),  # 5: ESC in a verb
        _row(0, high_pddl=long_plan),                       # 6: a plan over MAX_PLAN_STEPS
        _row(0, anns=[{"task_desc": "x"}] * 21),            # 7: more annotations than a row may hold
        _row(0, scene=dict(_row(0)["scene"], objects={"Apple": 10**9})),  # 8: a billion apples
        "[1, 2]",                                           # 9: not a JSON object
        _row(0, anns=[{"task_desc": 5, "high_descs": []}]),  # 10: a number for the instruction
        json.dumps(_row(1)),                                # 11: good
    ]


def test_bad_rows_are_skipped_with_escaped_warnings_on_stderr_and_stdout_holds_only_the_json(tmp_path):
    src = _src(tmp_path, _bad_rows())
    rc, stdout, err = _alfred(src, tmp_path / "ds", NO_RENDER)
    assert_clean(rc, err, {0})
    stats = json.loads(stdout)  # the whole of stdout: no warning mixed in
    assert stats["trajectories_read"] == 2 and stats["bad_rows"] == 9 and stats["trajectories_skipped"] == {"unknown_verb": 1}
    assert stats["trajectories_converted"] == 1 and stats["task_types"] == {json.loads(LINES[1])["task_type"]: 1}
    warnings = [x for x in err.splitlines() if x.startswith("warning: ")]
    expect = {1: "field 'trial' must be a string, got a number", 2: "field 'task_type' must be a string, got a boolean",
              3: "unknown task type 'make_coffee'", 4: "unknown task type '\\x1b]0;pwned\\x07'",
              5: "unknown verb '\\x1b]0;pwned\\x07'", 6: "1001 high-level steps, more than the 1000",
              7: "21 annotations, more than the 20", 8: "more than 100 instances", 9: "not a JSON object",
              10: "field 'anns[0].task_desc' must be a string, got a number"}
    for line, needle in expect.items():
        assert any(w.startswith(f"warning: {src}:{line}: ") and needle in w for w in warnings), (line, warnings)
    assert len(warnings) == 10


def test_sft_expert_skips_the_same_bad_rows_with_warnings_on_stderr(tmp_path):
    src = _src(tmp_path, _bad_rows())
    rc, stdout, err = _sft(src, tmp_path / "sft", NO_RENDER)
    assert_clean(rc, err, {0})
    stats = json.loads(stdout)
    assert stats["bad_rows"] == 9 and stats["skipped"] == 1  # the ESC verb: no episode
    warnings = [x for x in err.splitlines() if x.startswith("warning: ")]
    assert len(warnings) == 10 and any(f"{src}:5: cannot build its episode" in w and "\\x1b" in w for w in warnings)
    assert {r["task_type"] for r in map(json.loads, (tmp_path / "sft" / "sft.jsonl").read_text().splitlines())} == \
        {json.loads(LINES[1])["task_type"]}


def test_a_line_over_the_row_limit_is_refused_by_number_without_being_held(tmp_path):
    from embrl.data.alfred import MAX_ROW_BYTES, ConversionReport, read_trajectories

    src = tmp_path / "src.jsonl"
    with open(src, "w") as f:
        f.write(LINES[0] + "\n")
        f.write('{"task_type": "' + "x" * (MAX_ROW_BYTES + 10) + '"}\n')
        f.write(LINES[1])  # the last line, without a newline
    report = ConversionReport()
    assert [t.trial for t in read_trajectories(str(src), report)] == [json.loads(LINES[i])["trial"] for i in (0, 1)]
    assert report.errors == [f"{src}:2: the line is longer than {MAX_ROW_BYTES} bytes"] and report.bad_rows == 1


def test_overlong_error_names_the_row_and_the_length_and_exits_2(tmp_path, monkeypatch):
    monkeypatch.setattr("embrl.data.rft_dataset._token_counter", lambda path: (lambda text: len(text.split())))
    src = _src(tmp_path, LINES[:2])
    out = tmp_path / "ds"
    rc, stdout, err = _alfred(src, out, "--tokenizer", "words", NO_RENDER, "data.prompt_max_len=10", "data.overlong=error")
    assert_clean(rc, err, {2})
    last = err.strip().splitlines()[-1]
    assert f"{src}:1: step 0: prompt has" in last and "data.prompt_max_len=10" in last and "data.overlong" in last
    assert stdout == "" and not out.exists()


def test_the_answer_length_check_skips_rows_whose_messages_are_not_objects(capsys):
    from embrl.data.target_room import assistant_lengths, check_room

    tok = lambda text, add_special_tokens: {"input_ids": text.split()}  # noqa: E731
    rows = [{"messages": [{"role": "user", "content": "p"}, {"role": "assistant", "content": "a b c"}], "source": "s:1"},
            {"messages": ["not an object", {"role": "assistant", "content": "a"}], "source": "s:2"},
            {"messages": [{"role": "user", "content": "p"}], "source": f"s:{ESC}"}]
    assert assistant_lengths(rows, tok) == [3]
    out, err = capsys.readouterr()
    assert out == "" and err.count("warning: ") == 2 and "s:2: skipped" in err and "s:\\x1b]0;pwned\\x07" in err
    assert check_room([3, 9], {"eval.max_new_tokens": 5}, f"rows{ESC}", 1.0) == [
        "warning: 'eval.max_new_tokens'=5 cuts 1 of 2 expert answers in rows\\x1b]0;pwned\\x07 (tokens: median 9, p90 9, max 9)"]


def test_the_feeder_names_a_dataset_row_without_its_fields():
    from embrl.data.feeder import PromptFeeder
    from embrl.errors import InputError

    rows = [{"id": "a", "message": "[]", "label": ["goto bed"]}, {"id": "b", "label": []}]
    with pytest.raises(InputError, match="row 1 has no field 'message'"):
        PromptFeeder(rows, 1, 1, 1, 0, 0)
    with pytest.raises(InputError, match="empty"):
        PromptFeeder([], 1, 1, 1, 0, 0)


@pytest.mark.parametrize("content, needle", [("{broken", "not JSON"), ('{"a": 1}', "JSON list of strings"),
                                             ("[5]", "JSON list of strings")])
def test_sft_experts_examples_file_is_checked_before_anything_is_written(tmp_path, content, needle):
    (tmp_path / "ex.json").write_text(content)
    out = tmp_path / "sft"
    rc, stdout, err = run("data", "sft-expert", "--src", str(_src(tmp_path, LINES[:1])), "--out", str(out),
                          "--examples", str(tmp_path / "ex.json"), NO_RENDER)
    assert_clean(rc, err, {2})
    assert needle in err and str(tmp_path / "ex.json") in err and not out.exists() and stdout == ""

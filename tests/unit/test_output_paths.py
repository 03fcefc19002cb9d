"""File names built from input fields (trial ids, subset names) stay inside the output directory."""

import json
import os

import pytest

from embrl.config import load_config
from embrl.data.rft_dataset import build_rft_samples
from embrl.data.sft_expert import build_sft_expert
from embrl.evaluation.runner import evaluate
from embrl.filenames import safe_filename
from tests.conftest import SUBSET_TRAIN, SUBSET_VALID


def _files_under(root):
    return {os.path.join(d, f) for d, _, fs in os.walk(root) for f in fs}


def _hostile_src(tmp_path, n=2):
    """Trials that name an absolute path (a directory that exists, so a naive join would write there) and a
    parent-relative one."""
    (tmp_path / "abs").mkdir()
    rows = [json.loads(line) for line in open(SUBSET_TRAIN).readlines()[:n]]
    rows[0]["trial"] = str(tmp_path / "abs" / "x")
    rows[1]["trial"] = "../../x"
    src = tmp_path / "src.jsonl"
    src.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return str(src)


@pytest.mark.parametrize("value", ["/abs/x", "../../x", "..", ".", "", "a/../../b", "x\x00y", "\ud800", "é" * 300])
def test_safe_filename_is_one_component(value):
    name = safe_filename(value)
    assert name and "/" not in name and "\x00" not in name and not name.startswith(".")
    assert os.path.dirname(os.path.join("/out", name)) == "/out"
    assert len(name) <= 140


def test_safe_filename_keeps_plain_names_and_separates_look_alikes():
    assert safe_filename("trial_T20190909_070538_437648") == "trial_T20190909_070538_437648"
    assert safe_filename("a/b") != safe_filename("a_b") and safe_filename("a/b") != safe_filename("a?b")


def test_rft_images_stay_in_the_dataset(tmp_path):
    src = _hostile_src(tmp_path)
    out = tmp_path / "out" / "images"
    out.mkdir(parents=True)
    rows, stats = build_rft_samples(src, load_config(None), image_dir=str(out), progress=False)
    assert stats["trajectories_converted"] == 2 and rows
    written = _files_under(tmp_path) - {src}
    assert written and all(p.startswith(str(out) + os.sep) for p in written), sorted(written)
    assert all(os.path.dirname(r["image"]) == str(out) for r in rows)
    assert {r["trial"] for r in rows} == {str(tmp_path / "abs" / "x"), "../../x"}  # the field itself is kept


def test_sft_expert_images_stay_in_the_dataset(tmp_path):
    src = _hostile_src(tmp_path)
    out = tmp_path / "out"
    stats = build_sft_expert(src, str(out), load_config(None, ["data.sft_replan_rows=1"]), progress=False)
    assert stats["rows"] >= 2
    written = _files_under(tmp_path) - {src}
    assert any(p.endswith(".png") for p in written)
    assert all(p.startswith(str(out) + os.sep) for p in written), sorted(written)


def test_eval_records_of_hostile_subset_names_stay_in_eval_out(tmp_path):
    uid = sorted(f"{r['task_dir']}/{r['trial']}" for r in map(json.loads, open(SUBSET_VALID)))[0]
    (tmp_path / "abs").mkdir()
    names = [str(tmp_path / "abs" / "s"), "../../s"]
    splits = tmp_path / "splits.json"
    splits.write_text(json.dumps({n: [{"task": uid, "instruction": "do it"}] for n in names}))
    out = tmp_path / "eval"
    res = evaluate(load_config(None, [f"eval.src={SUBSET_VALID}", f"eval.splits={splits}", f"eval.out={out}", "eval.policy=expert"]))
    assert res["episodes"] == 2
    written = _files_under(tmp_path) - {str(splits)}
    records = [p for p in written if "episodes" in p]
    assert len(records) == 2
    assert all(p.startswith(str(out) + os.sep) for p in written), sorted(written)
    assert {json.load(open(p))["subset"] for p in records} == set(names)

import json
import os
import subprocess
import sys

import pytest

from embrl.actions import eb_alfred, eb_habitat, rft225
from embrl.config import load_config
from embrl.data.alfred import ConversionReport, read_trajectories, rft_actions
from embrl.data.rft_dataset import build_rft_samples
from embrl.prompts import check_length, rft_prompt
from tests.conftest import ROOT, SUBSET_TRAIN, shared_path


def test_action_spaces_have_embodiedbench_ids():
    eb = eb_alfred()
    assert len(eb) == 162 and len(rft225()) == 225 and len(eb_habitat()) == 70
    # ids as in EB-ALFRED's in-context examples
    assert [eb.id_of(a) for a in ("find a AlarmClock", "pick up the AlarmClock", "find a DeskLamp", "turn on the DeskLamp",
                                   "put down the object in hand", "open the Microwave", "slice the Bread")] == [57, 98, 63, 151, 133, 143, 161]
    scene = eb_alfred({"Cabinet": 3, "Apple": 2})
    tail = scene.actions[162:]
    assert tail == ["find a Apple_2", "find a Cabinet_2", "open the Cabinet_2", "close the Cabinet_2", "find a Cabinet_3", "open the Cabinet_3", "close the Cabinet_3"]
    assert eb_habitat().name_of(16) == "pick up the ball" and rft225().id_of("GOTO Dresser ") == 26
    with pytest.raises(KeyError, match="not an action"):
        rft225().id_of("fly away")


def _traj(high, task_type="pick_heat_then_place_in_recep"):
    line = json.dumps({"task_dir": "d", "trial": "t", "task_type": task_type, "pddl_params": {}, "anns": [{"task_desc": "x", "high_descs": []}], "high_pddl": high})
    return line


def _hp(verb, *args):
    return {"high_idx": 0, "discrete_action": {"action": verb, "args": list(args)}}


def test_verb_mapping_put_names_held_object_and_empty_args_are_inferred(tmp_path):
    f = tmp_path / "t.jsonl"
    f.write_text(_traj([_hp("GotoLocation", "countertop"), _hp("PickupObject", "apple"), _hp("GotoLocation", "microwave"),
                        _hp("HeatObject", ""), _hp("PutObject", "apple", "diningtable"), _hp("NoOp")]) + "\n")
    rep = ConversionReport()
    (traj,) = list(read_trajectories(str(f), rep))
    assert rft_actions(traj, rep) == ["goto countertop", "pickup apple", "goto microwave", "heat apple", "put apple"]
    assert rep.inferred == 1


def test_malformed_input_is_reported_with_file_and_line_and_the_rest_converts(tmp_path):
    good = _traj([_hp("GotoLocation", "dresser"), _hp("PickupObject", "alarmclock"), _hp("NoOp")], "pick_and_place_simple")
    no_plan = json.dumps({"task_type": "pick_and_place_simple", "anns": []})
    bad_verb = _traj([_hp("TeleportObject", "apple")])
    empty = _traj([_hp("GotoLocation", "sinkbasin"), _hp("CleanObject", "")])
    f = tmp_path / "mixed.jsonl"
    f.write_text("\n".join([good, "{broken json", no_plan, bad_verb, empty, good]) + "\n")
    cfg = load_config(None, ["data.render_observations=false"])
    rows, stats = build_rft_samples(str(f), cfg, progress=False)
    assert stats["trajectories_converted"] == 2 and stats["samples"] == 4
    errs = "\n".join(stats["errors"])
    assert f"{f}:2: broken JSON" in errs and f"{f}:3: missing field 'high_pddl'" in errs
    assert f"{f}:4: high_pddl[0] has unknown verb 'TeleportObject'" in errs
    assert f"{f}:5: high_pddl[1] CleanObject has an empty argument" in errs
    assert stats["trajectories_skipped"] == {"unknown_verb": 1, "empty_argument": 1}


def test_a_step_outside_the_225_map_keeps_its_trajectory_as_text_labels(tmp_path):
    """The map constrains the model's outputs, not the labels: the paper's count keeps such a trajectory."""
    high = [_hp("GotoLocation", "diningtable"), _hp("PickupObject", "butterknife"), _hp("GotoLocation", "fridge"),
            _hp("CoolObject", ""), _hp("GotoLocation", "cabinet"), _hp("PutObject", "butterknife", "cabinet"), _hp("NoOp")]
    f = tmp_path / "knife.jsonl"
    f.write_text(_traj(high, "pick_cool_then_place_in_recep") + "\n")
    rows, stats = build_rft_samples(str(f), load_config(None, ["data.render_observations=false"]), progress=False)
    acts = ["goto diningtable", "pickup butterknife", "goto fridge", "cool butterknife", "goto cabinet", "put butterknife"]
    assert "cool butterknife" not in rft225() and all(a in rft225() for a in acts if a != "cool butterknife")
    assert stats["trajectories_converted"] == 1 and stats["samples"] == 6 and stats["trajectories_skipped"] == {}
    assert stats["unmapped_actions"] == {"cool butterknife": 1} and stats["inferred_arguments"] == 1
    assert [r["label"] for r in rows] == [acts[n:] for n in range(6)] and rows[4]["history"] == acts[:4]
    assert "cool butterknife" in json.loads(rows[4]["message"])[0]["content"][-1]["text"]
    assert any("kept" in e and "cool butterknife" in e for e in stats["errors"])
    # the reward scores such a label by name: the mapped prefix counts, the unmapped step is never matched
    from embrl.reward import load_action_map, score_response

    amap = load_action_map()
    plan = [{"action_id": rft225().id_of(a), "action_name": a} for a in ("goto fridge", "goto cabinet")]
    resp = json.dumps({"reasoning_and_reflection": "", "visual_state_description": "", "language_plan": "", "executable_plan": plan})
    sc = score_response(resp, rows[2]["label"], amap)
    assert (sc.matched_prefix, sc.label_len) == (1, 4) and sc.accuracy_reward == pytest.approx(2 / 20)
    # the evaluation templates number past actions, and this one has no number: that combination still skips it
    _, ev = build_rft_samples(str(f), load_config(None, ["data.render_observations=false", "data.prompt_template=eb_alfred"]),
                              progress=False)
    assert ev["samples"] == 0 and ev["trajectories_skipped"] == {"unmapped_action": 1}
    assert any("needs an id" in e for e in ev["errors"])


def test_per_step_decomposition_spot_check_against_trajectories():
    cfg = load_config(None, ["data.render_observations=false"])
    rows, stats = build_rft_samples(SUBSET_TRAIN, cfg, progress=False)
    trajs = {f"{t.task_dir}/{t.trial}": t for t in read_trajectories(SUBSET_TRAIN)}
    space = rft225()
    for row in rows[::97]:
        t = trajs[row["task_id"]]
        acts = rft_actions(t)
        assert row["history"] == acts[: row["step"]] and row["label"] == acts[row["step"]:]
        assert row["instruction"] == t.anns[0]["task_desc"].strip()
        msg = json.loads(row["message"])
        assert msg[0]["role"] == "user" and msg[0]["content"][-1]["text"] == rft_prompt(row["instruction"], row["history"], space)
    assert stats["samples"] == sum(len(rft_actions(t)) for t in trajs.values())
    assert all(a in space for r in rows for a in r["label"] + r["history"])


def test_eb_alfred_per_step_prompts_are_one_per_expert_state(tmp_path):
    """An ALFRED step that adds no EB-ALFRED action (a GotoLocation folded into the next `find`) starts where the
    step before it starts: its prompt and label would repeat that step's, so it is skipped and counted."""
    from embrl.data.rft_dataset import _eb_alfred_steps

    cfg = load_config(None, ["data.render_observations=false", "data.action_space=eb_alfred", "data.prompt_template=eb_alfred"])
    trajs = list(read_trajectories(SUBSET_TRAIN))[:40]
    src = [line for line in open(SUBSET_TRAIN) if line.strip()][:40]
    (tmp_path / "forty.jsonl").write_text("".join(src))
    rows, stats = build_rft_samples(str(tmp_path / "forty.jsonl"), cfg, progress=False)
    assert len({(r["task_id"], tuple(r["history"])) for r in rows}) == len(rows)
    expected, repeats = {}, 0
    for t in trajs:
        steps = _eb_alfred_steps(t)
        if steps is None:
            continue
        actions, spans = steps[0], steps[1]
        starts = [a for a, _ in spans if a < len(actions)]
        expected[t.uid] = sorted(set(starts))
        repeats += len(starts) - len(set(starts))
    got = {}
    for r in rows:
        got.setdefault(r["task_id"], []).append(len(r["history"]))
    assert {k: sorted(v) for k, v in got.items()} == expected
    assert stats["repeated_steps_skipped"] == repeats > 0


def test_annotation_modes_are_deterministic():
    rows_all, _ = build_rft_samples(SUBSET_TRAIN, load_config(None, ["data.annotation=all", "data.render_observations=false"]), progress=False)
    rows_first, _ = build_rft_samples(SUBSET_TRAIN, load_config(None, ["data.render_observations=false"]), progress=False)
    a, _ = build_rft_samples(SUBSET_TRAIN, load_config(None, ["data.annotation=seeded", "data.render_observations=false"]), progress=False)
    b, _ = build_rft_samples(SUBSET_TRAIN, load_config(None, ["data.annotation=seeded", "data.render_observations=false"]), progress=False)
    assert len(rows_all) > 2.5 * len(rows_first) and [r["id"] for r in a] == [r["id"] for r in b]
    assert {r["annotation"] for r in a} != {0}


def test_prompt_length_accounting_drop_truncate_error():
    count = lambda s: len(s.split())  # noqa: E731
    text = " ".join(f"w{i}" for i in range(100))
    assert check_length(text, count, 200, "drop")[1].kept
    assert not check_length(text, count, 50, "drop")[1].kept
    out, chk = check_length(text, count, 60, "truncate")
    assert chk.truncated and count(out) <= 60 and out.endswith("w99")
    with pytest.raises(ValueError, match="prompt_max_len"):
        check_length(text, count, 50, "error")


@pytest.mark.skipif(not os.path.exists(shared_path("data", "alfred", "alfred_train.jsonl")), reason="needs ../shared")
def test_full_train_conversion_counts():
    cfg = load_config(None, ["data.render_observations=false"])
    rows, stats = build_rft_samples(shared_path("data", "alfred", "alfred_train.jsonl"), cfg, progress=False)
    # the paper's 43,898, the 'cool butterknife' trajectory (17 steps) included: the map constrains outputs, not labels
    assert stats["samples"] == 43898 and stats["trajectories_converted"] == 6574
    assert stats["unmapped_actions"] == {"cool butterknife": 1} and stats["inferred_arguments"] == 22


def test_cli_data_alfred_writes_a_loadable_dataset(tmp_path):
    from datasets import load_from_disk

    out = tmp_path / "rft"
    p = subprocess.run([sys.executable, "-m", "launch.cli", "data", "alfred", "--src", SUBSET_TRAIN, "--out", str(out), "data.max_samples=40"],
                       cwd=ROOT, capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    ds = load_from_disk(str(out / "hf"))
    stats = json.loads((out / "stats.json").read_text())
    assert len(ds) == stats["samples"] == 40 and stats["images"] == {"rendered": 40}
    assert os.path.isfile(ds[0]["image"]) and (out / "train.parquet").exists()
    assert set(["id", "task_id", "trial", "task_type", "step", "instruction", "history", "label", "image", "message", "action_space"]) <= set(ds.column_names)


def test_original_alfred_tree_layout_with_frames(tmp_path):
    """<split>/<task_dir>/<trial>/traj_data.json, as ALFRED ships it; step n's image is its first frame."""
    rec = json.loads(open(SUBSET_TRAIN).readline())
    traj = {"task_id": rec["trial"], "task_type": rec["task_type"], "pddl_params": rec["pddl_params"],
            "turk_annotations": {"anns": [dict(a, assignment_id="x", votes=[1]) for a in rec["anns"]]},
            "plan": {"high_pddl": rec["high_pddl"], "low_actions": []}, "scene": {"floor_plan": "FloorPlan301", "scene_num": 301},
            "images": [{"high_idx": h, "image_name": f"{h:09d}.png"} for h in range(len(rec["high_pddl"])) for _ in range(2)]}
    d = tmp_path / "train" / rec["task_dir"] / rec["trial"]
    (d / "raw_images").mkdir(parents=True)
    (d / "traj_data.json").write_text(json.dumps(traj))
    frames = tmp_path / "frames"
    (frames / "train" / rec["task_dir"] / rec["trial"] / "raw_images").mkdir(parents=True)
    for h in range(len(rec["high_pddl"])):
        (frames / "train" / rec["task_dir"] / rec["trial"] / "raw_images" / f"{h:09d}.jpg").write_bytes(b"jpg")
    cfg = load_config(None, ["data.render_observations=false"])
    rows, stats = build_rft_samples(str(tmp_path / "train"), cfg, images_root=str(frames), progress=False)
    assert stats["trajectories_converted"] == 1 and stats["images"] == {"frames": len(rows)}
    assert [r["step"] for r in rows] == list(range(len(rows))) and rows[0]["task_id"] == f"{rec['task_dir']}/{rec['trial']}"
    assert rows[2]["image"].endswith(f"{2:09d}.jpg") and os.path.isfile(rows[2]["image"])
    assert rows[0]["instruction"] == rec["anns"][0]["task_desc"].strip()

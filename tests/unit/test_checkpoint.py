"""Checkpoints: the old one survives until the new one is complete, files are fsynced, loading runs no code."""

import json
import os
import pickle
import types

import pytest
import torch

from embrl import checkpoint as ckpt


def _write(root, step, payload):
    tmp = ckpt.tmp_dir(str(root), step)
    with open(os.path.join(tmp, "state.json"), "w") as f:
        json.dump(payload, f)
    return ckpt.finalize(tmp, str(root), step, {"step": step})


def _payload(path):
    with open(os.path.join(path, "state.json")) as f:
        return json.load(f)


def test_rewriting_a_step_replaces_it(tmp_path):
    _write(tmp_path, 5, {"v": 1})
    final = _write(tmp_path, 5, {"v": 2})
    assert _payload(final) == {"v": 2}
    assert sorted(os.listdir(tmp_path)) == ["step_000005"]


def test_a_crash_while_renaming_in_keeps_the_old_checkpoint(tmp_path, monkeypatch):
    _write(tmp_path, 5, {"v": 1})
    tmp = ckpt.tmp_dir(str(tmp_path), 5)
    with open(os.path.join(tmp, "state.json"), "w") as f:
        json.dump({"v": 2}, f)
    real = os.replace

    def crash_on_the_new_one(src, dst):
        if os.path.basename(src).startswith(".tmp_step_"):
            raise OSError("disk gone")
        real(src, dst)

    monkeypatch.setattr(ckpt.os, "replace", crash_on_the_new_one)
    with pytest.raises(OSError):
        ckpt.finalize(tmp, str(tmp_path), 5, {"step": 5})
    monkeypatch.setattr(ckpt.os, "replace", real)
    latest = ckpt.latest_checkpoint(str(tmp_path))
    assert latest == str(tmp_path / "step_000005") and _payload(latest) == {"v": 1}


def test_a_crash_after_the_rename_drops_the_leftover_old_copy(tmp_path):
    _write(tmp_path, 5, {"v": 2})
    old = tmp_path / ".old_step_000005"
    old.mkdir()
    (old / ckpt.COMPLETE).write_text("{}")
    (old / "state.json").write_text(json.dumps({"v": 1}))
    assert _payload(ckpt.latest_checkpoint(str(tmp_path))) == {"v": 2}
    assert not old.exists()


def test_every_file_is_fsynced_before_the_rename(tmp_path, monkeypatch):
    synced = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(ckpt.os, "fsync", lambda fd: synced.append(os.readlink(f"/proc/self/fd/{fd}")) or real_fsync(fd))
    renamed = []
    monkeypatch.setattr(ckpt.os, "replace", lambda a, b: renamed.append((list(synced), a)) or real_replace(a, b))
    _write(tmp_path, 1, {"v": 1})
    before, src = renamed[0]
    assert src.endswith(".tmp_step_000001")
    assert {os.path.join(src, "state.json"), os.path.join(src, ckpt.COMPLETE), src} <= set(before)
    assert str(tmp_path) in synced  # the rename itself


class _RunsCode:
    def __reduce__(self):
        return (os.system, ("touch " + os.environ["EMBRL_PWNED"],))


def test_resume_loads_tensors_without_running_pickled_code(tmp_path, monkeypatch):
    from embrl.learner.policy import PolicyLearner

    marker = tmp_path / "pwned"
    monkeypatch.setenv("EMBRL_PWNED", str(marker))
    torch.save({"model": {}, "step": _RunsCode()}, tmp_path / "learner_rank0.pt")
    learner = types.SimpleNamespace(engine=None, rank=0)
    with pytest.raises(pickle.UnpicklingError):
        PolicyLearner.load_state(learner, str(tmp_path))
    assert not marker.exists()


def test_broken_json_message_reads_once(tmp_path):
    from embrl.data.alfred import ConversionReport, read_trajectories

    f = tmp_path / "t.jsonl"
    f.write_text('{"task_type" 1}\n{"task_type": "abc')  # the last line has no newline: the string is unterminated
    report = ConversionReport()
    assert list(read_trajectories(str(f), report)) == []
    assert report.errors[0] == f"{f}:1: broken JSON (Expecting ':' delimiter at column 14)"
    assert report.errors[1] == f"{f}:2: broken JSON (Unterminated string starting at column 15)"


# ------------------------------------------------------------------ damaged checkpoints (resume=auto falls back)

def _write_run(root, step):
    tmp = ckpt.tmp_dir(str(root), step)
    torch.save({"w": torch.arange(1000.0) * step}, os.path.join(tmp, "learner_rank0.pt"))
    with open(os.path.join(tmp, "driver_state.json"), "w") as f:
        json.dump({"step": step, "feeder": list(range(200))}, f)
    return ckpt.finalize(tmp, str(root), step, {"step": step})


def _truncate(path, keep=0.5):
    data = open(path, "rb").read()
    with open(path, "wb") as f:
        f.write(data[: int(len(data) * keep)])


@pytest.mark.parametrize("victim", ["learner_rank0.pt", "driver_state.json"])
def test_resume_auto_passes_over_a_truncated_newest_checkpoint_naming_it(tmp_path, victim):
    good = _write_run(tmp_path, 2)
    bad = _write_run(tmp_path, 4)
    _truncate(os.path.join(bad, victim))
    warnings = []
    assert ckpt.resolve_resume("auto", str(tmp_path), warn=warnings.append) == good
    assert len(warnings) == 1 and bad in warnings[0] and victim in warnings[0]
    assert torch.load(os.path.join(good, "learner_rank0.pt"), weights_only=True)["w"][1] == 2.0


def test_a_checkpoint_without_sizes_is_still_checked_by_reading_it(tmp_path):
    good = _write_run(tmp_path, 1)
    bad = _write_run(tmp_path, 2)
    with open(os.path.join(bad, ckpt.COMPLETE), "w") as f:  # a marker of an older embrl: no file sizes
        json.dump({"step": 2}, f)
    _truncate(os.path.join(bad, "learner_rank0.pt"))
    assert "learner_rank0.pt is not a readable torch file" in ckpt.damage(bad)
    assert ckpt.latest_checkpoint(str(tmp_path)) == good
    with open(os.path.join(good, ckpt.COMPLETE), "w") as f:
        json.dump({"step": 1}, f)
    with open(os.path.join(good, "driver_state.json"), "w") as f:
        f.write('{"step": 1, "feed')
    assert "JSONDecodeError" in ckpt.damage(good)


def test_every_checkpoint_damaged_or_a_named_damaged_one_stops_the_run(tmp_path):
    from embrl.errors import RunError

    a, b = _write_run(tmp_path, 1), _write_run(tmp_path, 2)
    os.remove(os.path.join(b, "driver_state.json"))
    with pytest.raises(RunError, match=r"'checkpoint.resume' .*step_000002 is damaged: driver_state.json is missing"):
        ckpt.resolve_resume(b, str(tmp_path))
    _truncate(os.path.join(a, "learner_rank0.pt"), 0.9)
    with pytest.raises(RunError, match=rf"every checkpoint under {tmp_path} is damaged \(2 found\)"):
        ckpt.resolve_resume("auto", str(tmp_path))
    assert ckpt.resolve_resume("auto", str(tmp_path / "none")) is None  # no checkpoint at all: a fresh start

"""metrics.jsonl across reruns: a fresh run into an output_dir replaces what an earlier run logged there, a resumed
run keeps the steps before its first and replaces the rest (as TensorBoard's purge_step does for the event files)."""

import json

from embrl.metrics import MetricsLogger


def _log(out, steps, purge_step=None, tag=0.0):
    log = MetricsLogger(str(out), tensorboard=False, purge_step=purge_step)
    for s in steps:
        log.log(s, {"train/reward": tag + s})
    log.close()


def _rows(out):
    return [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]


def test_a_fresh_run_replaces_and_a_resumed_run_continues(tmp_path):
    _log(tmp_path, [1, 2, 3, 4])
    _log(tmp_path, [1, 2], tag=10.0)  # a second fresh run into the same directory
    assert [(r["step"], r["train/reward"]) for r in _rows(tmp_path)] == [(1, 11.0), (2, 12.0)]
    _log(tmp_path, [1, 2, 3, 4, 5])
    _log(tmp_path, [4, 5, 6], purge_step=4, tag=100.0)  # resumed from step 3's checkpoint: its 4 and 5 are redone
    assert [(r["step"], r["train/reward"]) for r in _rows(tmp_path)] == [(1, 1.0), (2, 2.0), (3, 3.0), (4, 104.0), (5, 105.0), (6, 106.0)]


def test_a_resume_drops_the_killed_runs_torn_line(tmp_path):
    (tmp_path / "metrics.jsonl").write_text('{"step": 1, "x": 1}\n{"step": 2, "x": 2}\n{"step": 3, "x"')  # killed mid-write
    _log(tmp_path, [2], purge_step=2)
    assert [r["step"] for r in _rows(tmp_path)] == [1, 2]  # every line reads back


def test_tensorboard_shows_only_the_fresh_rerun(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    for tag, steps in ((0.0, [1, 2, 3]), (10.0, [1, 2])):
        log = MetricsLogger(str(tmp_path), tensorboard=True)
        for s in steps:
            log.log(s, {"train/reward": tag + s})
        log.close()
    acc = EventAccumulator(str(tmp_path / "tensorboard"))
    acc.Reload()
    assert [(e.step, e.value) for e in acc.Scalars("train/reward")] == [(1, 11.0), (2, 12.0)]

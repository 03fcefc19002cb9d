"""A run's output directory is its own: a second run into it stops at once (exit 3, the other's pid) instead of
interleaving metrics.jsonl; the lock dies with its holder; an unwritable checkpoint directory and a damaged resume
stop a training run before any actor starts."""

import os
import subprocess
import sys
import types

import pytest

from embrl.errors import RunError
from embrl.safe_io import LOCK_NAME, OutputLock

HOLD = "import sys, time; from embrl.safe_io import OutputLock; OutputLock(sys.argv[1]).acquire(); print('held', flush=True); time.sleep(60)"


def _holder(d):
    p = subprocess.Popen([sys.executable, "-c", HOLD, str(d)], stdout=subprocess.PIPE, text=True,
                         cwd=os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
    assert p.stdout.readline().strip() == "held"
    return p


def test_a_second_run_is_refused_with_the_holders_pid_and_the_lock_dies_with_it(tmp_path):
    p = _holder(tmp_path)
    try:
        with pytest.raises(RunError, match=rf"{tmp_path} is in use by another embrl run \(pid {p.pid}\)"):
            OutputLock(str(tmp_path)).acquire()
    finally:
        p.kill()
        p.wait()
    with OutputLock(str(tmp_path)) as lock:  # killed, not released: the kernel dropped its lock
        assert open(tmp_path / LOCK_NAME).read().strip() == str(os.getpid())
        with pytest.raises(RunError):  # a second lock in the same process is refused too
            OutputLock(str(tmp_path)).acquire()
    assert lock.fd is None


def test_a_planted_link_at_the_lock_path_is_not_followed(tmp_path):
    outside = tmp_path / "outside.txt"
    outside.write_text("keep")
    out = tmp_path / "run"
    out.mkdir()
    os.symlink(outside, out / LOCK_NAME)
    with pytest.raises(OSError):
        OutputLock(str(out)).acquire()
    assert outside.read_text() == "keep"


def _driver(tmp_path, **cfg):
    from actors.driver import RFTDriver

    d = RFTDriver.__new__(RFTDriver)  # the checks run before anything the constructor reads (model, dataset)
    d.cfg = types.SimpleNamespace(checkpoint=types.SimpleNamespace(resume=cfg.get("resume")))
    d.out_dir = str(tmp_path / "run")
    d.ckpt_root = cfg.get("ckpt_root", os.path.join(d.out_dir, "checkpoints"))
    d.started = False

    def _start_actors():
        d.started = True
    d._start_actors = _start_actors
    return d


def test_training_claims_its_outputs_before_any_actor_starts(tmp_path):
    busy = _driver(tmp_path)
    with OutputLock(busy.out_dir):
        with pytest.raises(RunError, match="in use by another embrl run"):
            busy.start()
    assert not busy.started
    (tmp_path / "file").write_text("")
    blocked = _driver(tmp_path, ckpt_root=str(tmp_path / "file" / "ckpt"))  # checkpoint.save_dir under a file
    with pytest.raises(NotADirectoryError):
        blocked.start()
    assert not blocked.started and blocked._lock is None  # released again: the next run may take the directory
    fine = _driver(tmp_path)
    fine.start()
    assert fine.started and fine._resume is None
    fine.release_outputs()


def test_a_damaged_resume_stops_before_any_actor_starts(tmp_path):
    from embrl import checkpoint as ckpt

    d = _driver(tmp_path, resume="auto")
    os.makedirs(d.ckpt_root)
    tmp = ckpt.tmp_dir(d.ckpt_root, 3)
    with open(os.path.join(tmp, "driver_state.json"), "w") as f:
        f.write("{}")
    ckpt.finalize(tmp, d.ckpt_root, 3, {"step": 3})
    with open(os.path.join(d.ckpt_root, "step_000003", "driver_state.json"), "w") as f:
        f.write("{")
    with pytest.raises(RunError, match="every checkpoint under .* is damaged"):
        d.start()
    assert not d.started

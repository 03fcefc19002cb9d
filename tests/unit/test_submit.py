"""`embrl submit` right after `ray start`: the head's job agent may not be up yet; the submission waits for it
(bounded), and any other error is raised at once, as a RunError."""

import pytest

from embrl.errors import RunError
from launch import submit as sub


class FakeClient:
    def __init__(self, errors):
        self.errors, self.calls = list(errors), 0

    def __call__(self, address):
        self.address = address
        return self

    def submit_job(self, entrypoint, runtime_env, submission_id=None):
        self.calls += 1
        if self.errors:
            raise self.errors.pop(0)
        return "raysubmit_1"


def _run(monkeypatch, errors, wait_s=60):
    import ray.job_submission

    fake = FakeClient(errors)
    monkeypatch.setattr(ray.job_submission, "JobSubmissionClient", fake)
    monkeypatch.setattr(sub.time, "sleep", lambda s: None)
    monkeypatch.setattr(sub, "AGENT_WAIT_S", wait_s)
    monkeypatch.setattr("actors.cluster.unreachable", lambda host, port, timeout_s: None)  # no dashboard to probe
    monkeypatch.chdir(sub.ROOT)  # the config is named as from the project dir
    return fake, sub.submit("http://127.0.0.1:8265", "configs/test_cpu.yaml", [], wait=False)


def test_waits_for_the_job_agent_of_a_just_started_head(monkeypatch):
    busy = RuntimeError("Request failed with status code 500: No available agent to submit job, please try again later.")
    fake, res = _run(monkeypatch, [busy, busy])
    assert fake.calls == 3 and res == {"job_id": "raysubmit_1", "status": "PENDING"}


def test_other_errors_and_a_missing_agent_past_the_bound_are_raised(monkeypatch):
    with pytest.raises(RunError, match="status code 400"):
        _run(monkeypatch, [RuntimeError("Request failed with status code 400: bad runtime_env")])
    with pytest.raises(RunError, match="No available agent"):
        _run(monkeypatch, [RuntimeError("No available agent to submit job")] * 3, wait_s=-1)

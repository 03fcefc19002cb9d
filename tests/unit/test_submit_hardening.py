"""`embrl submit` uploads what git tracks plus what the user names, never a secret or a weight file (even a tracked
or named one), from a staging copy that is removed afterwards; a dashboard or a cluster that is not there, or
accepts connections and never answers, is one `error:` line (exit 3) within seconds, never a hang."""

import contextlib
import io
import os
import shutil
import socket
import subprocess
import sys
import time

import pytest

from embrl.errors import InputError, RunError
from launch import submit as sub
from launch.cli import main
from tests.conftest import ROOT

SECRETS = [".env", ".env.local", ".ssh/id_ed25519", "id_rsa", ".aws/credentials", ".netrc", "server.pem", ".hf_token",
           "weights.bin", "model.gguf", "model.pth", "embrl/ckpt.safetensors", "runs/x/metrics.jsonl", "my_token.txt"]
SOURCE = ["pyproject.toml", "embrl/__init__.py", "embrl/tokenizer_utils.py", "configs/a.yaml", "data/tiny.jsonl"]


def _write(root, rel, data="x\n"):
    path = root / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(data)


def _git(root, *args):
    env = {k: v for k, v in os.environ.items() if not k.startswith("GIT_")}
    subprocess.run(["git", "-C", str(root), *args], check=True, capture_output=True, env=env, timeout=60)


@pytest.fixture
def repo(tmp_path):
    if not shutil.which("git"):
        pytest.skip("git is not installed")
    # a checkout with every secret and weight above tracked (forced past the ignore file), and an untracked file
    root = tmp_path / "repo"
    for rel in SOURCE + SECRETS:
        _write(root, rel)
    _write(root, ".gitignore", "runs/\n")
    _git(root, "init", "-q")
    _git(root, "add", "-f", "--", *SOURCE, *SECRETS, ".gitignore")
    _write(root, "extra/data.jsonl", "{}\n")  # untracked: only when named
    return root


def test_the_upload_is_the_tracked_source_without_secrets_or_weights(repo):
    assert sub.upload_files(str(repo)) == sorted(SOURCE)


def test_a_named_include_is_added_and_a_named_directory_skips_what_it_holds_of_the_deny_list(repo):
    _write(repo, "extra/.env", "KEY=1\n")
    _write(repo, "extra/sub/model.pt")
    assert sub.upload_files(str(repo), ["extra/data.jsonl"]) == sorted(SOURCE + ["extra/data.jsonl"])
    assert sub.upload_files(str(repo), ["extra"]) == sorted(SOURCE + ["extra/data.jsonl"])


@pytest.mark.parametrize("name, reason", [
    (".env", r"never uploaded \(matches '.env\*'\)"),
    ("weights.bin", r"matches '\*.bin'"),
    (".ssh", r"matches '.ssh'"),
    ("nope.jsonl", "no such file"),
    ("../elsewhere.jsonl", "outside"),
    ("notes.txt", r"matches '.env\*'"),  # a link whose target is a secret
    ("data/out", "a link to outside"),
])
def test_a_named_include_that_is_denied_missing_or_outside_is_refused(repo, tmp_path, name, reason):
    os.symlink(".env", repo / "notes.txt")
    os.symlink(str(tmp_path), repo / "data" / "out")
    with pytest.raises(InputError, match=reason) as e:
        sub.upload_files(str(repo), [name])
    assert name in str(e.value)


def test_a_tracked_link_is_uploaded_only_when_it_points_at_an_allowed_file_inside(repo, tmp_path):
    (tmp_path / "home_secret.txt").write_text("s\n")
    os.symlink("../configs/a.yaml", repo / "data" / "a.yaml")
    os.symlink("../.netrc", repo / "data" / "plain.txt")
    os.symlink(str(tmp_path / "home_secret.txt"), repo / "data" / "readme.txt")
    _git(repo, "add", "data")
    assert sub.upload_files(str(repo)) == sorted(SOURCE + ["data/a.yaml"])


def test_without_git_the_packages_and_pyproject_are_uploaded(tmp_path):
    for rel in ["embrl/x.py", "embrl/__pycache__/x.cpython-311.pyc", "configs/a.yaml", "configs/.env", "pyproject.toml",
                "notes/private.txt", "launch/model.pt", "README.md"]:
        _write(tmp_path, rel)
    assert sub.upload_files(str(tmp_path)) == ["configs/a.yaml", "embrl/x.py", "pyproject.toml"]


def test_an_upload_over_rays_limit_is_refused_with_its_size_and_largest_files(repo, monkeypatch):
    _write(repo, "extra/big.jsonl", "y" * 3 * 2 ** 20)
    monkeypatch.setattr(sub, "MAX_UPLOAD_BYTES", 2 * 2 ** 20)
    with pytest.raises(InputError, match=r"would be 3\.0 MiB, over Ray's 2 MiB limit; largest: extra/big\.jsonl \(3\.0 MiB\)"):
        sub.upload_files(str(repo), ["extra/big.jsonl"])


class Client:
    """A JobSubmissionClient that records what the working_dir held when the job was submitted."""

    def __init__(self, error=None):
        self.error, self.seen = error, None

    def __call__(self, address):
        return self

    def submit_job(self, entrypoint, runtime_env, submission_id=None):
        wd = runtime_env["working_dir"]
        self.entrypoint, self.wd = entrypoint, wd
        self.seen = sorted(os.path.relpath(os.path.join(d, f), wd) for d, _, fs in os.walk(wd) for f in fs)
        if self.error:
            raise self.error
        return "raysubmit_1"


@pytest.mark.parametrize("error", [None, RuntimeError("Request failed with status code 400: bad runtime_env")])
def test_submit_uploads_a_staging_copy_of_the_chosen_files_and_removes_it(repo, monkeypatch, error):
    import ray.job_submission

    client = Client(error)
    monkeypatch.setattr(ray.job_submission, "JobSubmissionClient", client)
    monkeypatch.setattr("actors.cluster.unreachable", lambda host, port, timeout_s: None)
    monkeypatch.setattr(sub, "ROOT", str(repo))
    monkeypatch.chdir(repo / "configs")  # the config is named from where the command runs
    _write(repo, "configs/local.yaml")  # untracked: uploaded because it is the config
    with contextlib.ExitStack() as stack:
        if error:
            stack.enter_context(pytest.raises(RunError, match="status code 400"))
        sub.submit("http://127.0.0.1:8265", "local.yaml", ["rft.steps=1"], wait=False, include=["extra/data.jsonl"])
    assert client.seen == sorted(SOURCE + ["configs/local.yaml", "extra/data.jsonl"])
    assert client.entrypoint == "python -m launch.cli train --config configs/local.yaml rft.steps=1"
    assert not client.wd.startswith(str(repo)) and not os.path.exists(client.wd)


def _cli(*argv):
    err, out = io.StringIO(), io.StringIO()
    t0 = time.time()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        rc = main(list(argv))
    return rc, err.getvalue(), time.time() - t0


def _closed_port():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


@contextlib.contextmanager
def _silent_listener():
    """A port that completes TCP handshakes (the kernel's backlog) and never answers a byte."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(8)
    try:
        yield s.getsockname()[1]
    finally:
        s.close()  # resets the waiting connection: the abandoned request's thread ends


def _assert_one_error_line(rc, err, elapsed, *needles):
    assert rc == 3, err[-2000:]
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert last.startswith("error: ") and all(n in last for n in needles), err[-2000:]
    assert sum(line.startswith("error: ") for line in err.splitlines()) == 1
    assert elapsed < 8, elapsed


def test_submit_to_a_closed_port_is_one_error_line_at_once(monkeypatch):
    monkeypatch.chdir(ROOT)
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    address = f"http://127.0.0.1:{_closed_port()}"
    rc, err, elapsed = _cli("submit", "--address", address, "--config", "configs/dry_run.yaml")
    _assert_one_error_line(rc, err, elapsed, f"no Ray dashboard answered at {address} within 10 s: connection refused")


SUBMIT = """
import sys, time
import ray.job_submission  # imported before the clock starts: the deadline is what is measured
from launch import submit as sub
from launch.cli import main
sub.PROBE_TIMEOUT_S = 1.5
t0 = time.time()
rc = main(["submit", "--address", sys.argv[1], "--config", "configs/dry_run.yaml"])
print(f"{time.time() - t0:.2f} {rc}")
"""


def test_submit_to_a_port_that_never_answers_stops_at_the_deadline():
    # a subprocess with token auth off: Ray 2.61's client otherwise refuses at once when no token is stored (the
    # setting is read once per process), and the deadline is what this tests
    env = dict(os.environ, RAY_ADDRESS="http://127.0.0.1:1", RAY_AUTH_MODE="disabled")  # RAY_ADDRESS: Ray's override
    with _silent_listener() as port:
        address = f"http://127.0.0.1:{port}"
        p = subprocess.run([sys.executable, "-c", SUBMIT, address], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    took, rc = p.stdout.strip().splitlines()[-1].split()
    _assert_one_error_line(int(rc), p.stderr, float(took), f"no Ray dashboard answered at {address} within 1.5 s", "sent no version")
    assert float(took) >= 1.5


JOIN = """
import sys, time
import ray  # imported before the clock starts: the deadlines are what is measured
import actors.cluster as cluster
from embrl.config import load_config
from embrl.errors import RunError
cluster.PROBE_TIMEOUT_S, cluster.JOIN_TIMEOUT_S = 1.0, 3.0
cfg = load_config(None, ["resources.use_gpu=false"] + sys.argv[1:])
t0 = time.time()
try:
    cluster.init_ray(cfg)
except RunError as e:
    print(f"{time.time() - t0:.1f} RunError: {e}")
"""


@pytest.mark.parametrize("how", ["closed", "silent"])
def test_joining_a_dead_or_silent_cluster_is_a_run_error_within_its_deadline(how):
    # a subprocess: a ray.init left behind in its thread must not share this process with other tests
    env = {k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS", "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER")}
    env["RAY_AUTH_MODE"] = "disabled"  # so that ray.init tries to connect (with tokens on it stops at a missing one)
    with contextlib.ExitStack() as stack:
        port = _closed_port() if how == "closed" else stack.enter_context(_silent_listener())
        env["RAY_ADDRESS"] = f"127.0.0.1:{port}"
        t0 = time.time()
        p = subprocess.run([sys.executable, "-c", JOIN], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
        wall = time.time() - t0
    out = p.stdout.strip().splitlines()
    assert p.returncode == 0 and out and "RunError" in out[-1], (p.stdout[-2000:], p.stderr[-2000:])
    took, message = float(out[-1].split()[0]), out[-1].split(" RunError: ")[1]
    if how == "closed":
        assert message == f"no Ray cluster answered at 127.0.0.1:{port} (RAY_ADDRESS) within 1 s: connection refused"
        assert took < 1
    else:
        assert message == f"no Ray cluster answered at 127.0.0.1:{port} (RAY_ADDRESS) within 3 s: ray.init did not connect"
        assert 3 <= took < 5
    assert wall < 25, wall  # the abandoned ray.init does not hold the process at exit
    assert "SIGTERM handler is not set" not in p.stderr


def test_the_address_in_resources_is_named_as_such():
    env = {k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS", "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER")}
    port = _closed_port()
    p = subprocess.run([sys.executable, "-c", JOIN, f"resources.ray_address=ray://127.0.0.1:{port}"], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=60)
    assert f"RunError: no Ray cluster answered at ray://127.0.0.1:{port} (resources.ray_address) within 1 s: connection refused" in p.stdout, p.stderr[-2000:]

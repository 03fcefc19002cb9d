"""`embrl submit`: `ray job submit` for cluster training, with the runtime environment the actors need.

What is uploaded is chosen, not everything under the project dir minus a list: the files git tracks (without git,
the package dirs and pyproject.toml), the config, and the paths the caller names (`include`); never a secret or a
weight file, even a tracked or a named one (DENY). They are copied into a fresh staging directory, which is the
job's working_dir, removed once the job is submitted. Every call to the cluster has a deadline."""

from __future__ import annotations

import contextlib
import fnmatch
import os
import shlex
import shutil
import subprocess
import tempfile
import time
from typing import Dict, Iterator, List, Optional, Sequence

from actors.cluster import call_with_deadline, probe
from embrl.errors import InputError, RunError
from embrl.safe_io import printable, warn

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGES = ("embrl", "actors", "launch", "configs", "pyproject.toml")  # the upload when ROOT is not a git checkout
# never uploaded, tracked or named: matched (case-insensitively) against every component of a path
DENY = (".env*", ".ssh", "id_rsa*", "id_ed25519*", "id_ecdsa*", "*.pem", "*.key", ".netrc", ".aws", ".hf_token", "*token*",
        "credentials*", "*.bin", "*.gguf", "*.pth", "*.pt", "*.safetensors", "*.ckpt", "*.onnx", ".git", ".venv", "runs",
        "checkpoints")
DENY_EXCEPT = {"*token*": ("*tokeniz*", "*.py")}  # tokenizer.json, test_vision_tokens.py: vocabularies and source
# Ray applies ignore files inside the working_dir: a copied .gitignore would silently drop a named include
IGNORE_FILES = (".gitignore", ".rayignore")
MAX_UPLOAD_BYTES = 100 * 1024 ** 2  # Ray refuses a working_dir package of 100 MiB or more
TERMINAL = {"SUCCEEDED", "FAILED", "STOPPED"}
AGENT_WAIT_S = 60  # how long a submission waits for a just-started head's job agent
PROBE_TIMEOUT_S = 10.0  # TCP connect to the dashboard, then its version check
REQUEST_TIMEOUT_S = 30.0  # one status or logs request
UPLOAD_TIMEOUT_S = 300.0  # one submit_job: zips and uploads up to MAX_UPLOAD_BYTES


def denied(rel: str) -> Optional[str]:
    """The DENY pattern a relative path matches, or None."""
    for part in rel.replace("\\", "/").split("/"):
        part = part.lower()
        for pattern in DENY:
            if fnmatch.fnmatchcase(part, pattern) and not any(fnmatch.fnmatchcase(part, ok) for ok in DENY_EXCEPT.get(pattern, ())):
                return pattern
    return None


def _git_files(root: str, *args: str) -> Optional[List[str]]:
    try:
        p = subprocess.run(["git", "-C", root, "ls-files", "-z", *args], capture_output=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return [f for f in p.stdout.decode("utf-8", "surrogateescape").split("\0") if f] if p.returncode == 0 else None


def _walk(root: str, rel: str) -> List[str]:
    full = os.path.join(root, rel)
    if not os.path.isdir(full) or os.path.islink(full):
        return [rel]
    out = []
    for d, dirs, files in os.walk(full):
        dirs[:] = sorted(x for x in dirs if x != "__pycache__")
        out += [os.path.relpath(os.path.join(d, f), root) for f in sorted(files) if not f.endswith(".pyc")]
    return out


def _refused(root: str, rel: str) -> Optional[str]:
    """Why root/rel is not uploaded (a DENY pattern, its link's target's, a link out of root), or None."""
    real, top = os.path.realpath(os.path.join(root, rel)), os.path.realpath(root)
    if os.path.commonpath([real, top]) != top:
        return f"a link to outside {root}"
    pattern = denied(rel) or denied(os.path.relpath(real, top))
    return f"matches {pattern!r}" if pattern else None


def _named(root: str, path: str) -> str:
    """A named include as a path relative to root (a relative name is taken from root), refused when outside it,
    missing, or refused."""
    rel = os.path.relpath(os.path.abspath(os.path.join(root, path)), root)
    if rel == ".." or rel.startswith(".." + os.sep):
        raise InputError(f"include {printable(path)}: outside {root}; the job sees only files under it")
    if not os.path.lexists(os.path.join(root, rel)):
        raise InputError(f"include {printable(path)}: no such file or directory under {root}")
    why = _refused(root, rel)
    if why:
        raise InputError(f"include {printable(path)}: never uploaded ({why}): secrets and weights stay local; put "
                         "weights where the cluster can read them and name them in the config")
    return rel


def upload_files(root: str = ROOT, include: Sequence[str] = ()) -> List[str]:
    """The relative paths `embrl submit` uploads from root: what git tracks (without git, PACKAGES) and the named
    includes (a directory: the files under it), minus DENY, ignore files and links to outside root. A named
    include that is missing, outside root or denied is an InputError; so is a total over MAX_UPLOAD_BYTES."""
    root = os.path.abspath(root)
    tracked = _git_files(root)
    if not tracked:  # not a checkout, no git, or nothing tracked under root
        tracked = [f for p in PACKAGES if os.path.lexists(os.path.join(root, p)) for f in _walk(root, p)]
    else:
        untracked = [f for f in _git_files(root, "--others", "--exclude-standard") or []
                     if f.split("/")[0] in PACKAGES and not denied(f)]
        if untracked:
            warn(f"{len(untracked)} file(s) git does not track are not uploaded: {', '.join(untracked[:5])}"
                 f"{', ...' if len(untracked) > 5 else ''} (git add them, or name them with --include)")
    chosen, skipped = set(), set()
    named = [rel for path in include for rel in _walk(root, _named(root, path))]
    present = [f for f in tracked if os.path.lexists(os.path.join(root, f))]  # not a tracked file deleted since
    for rel in present + named:
        (skipped if _refused(root, rel) else chosen).add(os.path.normpath(rel))
    if skipped:
        warn(f"not uploaded (secrets, weights, run outputs, links out of {root}): {', '.join(sorted(skipped)[:5])}"
             f"{', ...' if len(skipped) > 5 else ''}")
    files = sorted(f for f in chosen if os.path.basename(f) not in IGNORE_FILES and os.path.isfile(os.path.join(root, f)))
    sizes = {f: os.path.getsize(os.path.join(root, f)) for f in files}
    total = sum(sizes.values())
    if total >= MAX_UPLOAD_BYTES:
        big = sorted(files, key=sizes.get, reverse=True)[:3]
        largest = ", ".join(f"{printable(f)} ({sizes[f] / 2 ** 20:.1f} MiB)" for f in big)
        raise InputError(f"the upload from {root} would be {total / 2 ** 20:.1f} MiB, over Ray's "
                         f"{MAX_UPLOAD_BYTES / 2 ** 20:.0f} MiB limit; largest: {largest}")
    return files


@contextlib.contextmanager
def staged_upload(root: str, files: Sequence[str]) -> Iterator[str]:
    """A fresh directory holding copies of root/files, removed when the block ends, however it ends."""
    stage = tempfile.mkdtemp(prefix="embrl-submit-")
    try:
        for rel in files:
            os.makedirs(os.path.join(stage, os.path.dirname(rel)), exist_ok=True)
            shutil.copy2(os.path.join(root, rel), os.path.join(stage, rel))
        yield stage
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def runtime_env(extra_env: Optional[Dict[str, str]] = None, use_gpu: bool = True, working_dir: str = ROOT) -> Dict:
    env = {"TOKENIZERS_PARALLELISM": "false", "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
    if not use_gpu:  # on GPU nodes the learner ranks size their threads to the node (actors/cluster.py actor_threads)
        env.update(OMP_NUM_THREADS="1", DS_ACCELERATOR="cpu", VLLM_ENABLE_V1_MULTIPROCESSING="0", VLLM_CPU_KVCACHE_SPACE="1")
    env.update(extra_env or {})
    return {"working_dir": working_dir, "env_vars": env}


def entrypoint(config: Optional[str], overrides: List[str], command: str = "train") -> str:
    args = ["--config", shlex.quote(config)] if config else []
    return " ".join(["python", "-m", "launch.cli", command, *args, *map(shlex.quote, overrides)])


def _config_in_upload(config: str, root: str) -> str:
    """The config as the job will name it: a path relative to root (the job's working directory)."""
    rel = os.path.relpath(os.path.abspath(config), root)
    if rel == ".." or rel.startswith(".." + os.sep):
        raise InputError(f"--config {printable(config)}: outside {root}; the job sees only files under it "
                         "(copy the config under it)")
    return rel


@contextlib.contextmanager
def _only_address(address: str) -> Iterator[None]:
    # JobSubmissionClient lets RAY_API_SERVER_ADDRESS or RAY_ADDRESS override its address: the one probed (and
    # printed) must be the one used
    saved = {k: os.environ.pop(k) for k in ("RAY_API_SERVER_ADDRESS", "RAY_ADDRESS") if k in os.environ}
    try:
        yield
    finally:
        os.environ.update(saved)


def _connect(address: str):
    from ray.job_submission import JobSubmissionClient

    # without a scheme Ray takes the address for the cluster's (GCS) and asks it where the dashboard is
    where = f"no Ray {'dashboard' if address.startswith(('http://', 'https://')) else 'cluster'} answered at {address}"
    probe(address, where, PROBE_TIMEOUT_S)
    with _only_address(address):
        return _call(lambda: JobSubmissionClient(address), PROBE_TIMEOUT_S,
                     f"{where} within {PROBE_TIMEOUT_S:g} s: it took the connection and sent no version",
                     f"the Ray dashboard at {address} refused the client")


def _call(fn, timeout_s: float, late: str, failed: str):
    """fn() under a deadline: RunError(late) past it, RunError(failed: the error) for any failure (a refusal, a
    404 from something that is not Ray, a token Ray wants)."""
    try:
        return call_with_deadline(fn, timeout_s, late)
    except RunError:
        raise
    except Exception as e:
        raise RunError(f"{failed}: {type(e).__name__}: {e}") from e


def submit(address: str, config: Optional[str], overrides: List[str], wait: bool = True, timeout_s: float = 3600,
           use_gpu: bool = True, job_id: Optional[str] = None, include: Sequence[str] = ()) -> Dict[str, str]:
    """Submits `embrl train` (config, overrides) to the cluster whose dashboard is at `address` and, with `wait`,
    follows it to the end or timeout_s. `include`: extra paths (relative to ROOT) to upload beside what git tracks."""
    include = list(include)
    if config:
        config = _config_in_upload(config, ROOT)
        include.append(config)
    files = upload_files(ROOT, include)  # bad input is refused before the cluster is asked anything
    command = entrypoint(config, overrides)
    client = _connect(address)
    total = sum(os.path.getsize(os.path.join(ROOT, f)) for f in files)
    print(f"uploading {len(files)} files ({total / 2 ** 20:.1f} MiB) from {ROOT} to {address}")
    late = (f"the Ray dashboard at {address} did not take the job within {UPLOAD_TIMEOUT_S:g} s "
            "(it may still arrive: ray job list)")
    with staged_upload(ROOT, files) as stage:
        env = runtime_env(use_gpu=use_gpu, working_dir=stage)
        deadline = time.time() + AGENT_WAIT_S
        while True:
            try:
                jid = _call(lambda: client.submit_job(entrypoint=command, runtime_env=env, submission_id=job_id),
                            UPLOAD_TIMEOUT_S, late, f"submitting the job to {address}")
                break
            except RunError as e:
                # right after `ray start` the head's job agent may not have registered yet (Ray says: try again later)
                if "No available agent" not in str(e) or time.time() > deadline:
                    raise
                time.sleep(2)
    print(f"submitted job {jid} to {address}: {command}")
    if not wait:
        return {"job_id": jid, "status": "PENDING"}
    lost = f"lost the Ray dashboard at {address} while following job {jid}, which may still run (ray job status {jid})"
    late = f"{lost}: no answer within {REQUEST_TIMEOUT_S:g} s"
    deadline = time.time() + timeout_s
    status = "PENDING"
    while time.time() < deadline:
        status = str(_call(lambda: client.get_job_status(jid), REQUEST_TIMEOUT_S, late, lost)).split(".")[-1]
        if status in TERMINAL:
            break
        time.sleep(2)
    logs = _call(lambda: client.get_job_logs(jid), REQUEST_TIMEOUT_S, late, lost)
    print(printable(logs[-4000:], keep_newlines=True))
    return {"job_id": jid, "status": status, "logs": logs}

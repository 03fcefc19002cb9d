"""A real two-node Ray cluster on one machine: each node in its own Linux network namespace, the two joined by a
veth pair (10.213.0.1 and 10.213.0.2, no route out, no NAT), started with launch/start_head.sh and
launch/start_worker.sh as the README's "Running on a GPU cluster" says. `embrl submit` runs a mock-engine RFT job
with one gloo learner rank and one engine on each node. Each node also has a disk of its own (a private tmpfs in its
own mount namespace, at the same path on both) beside the shared one (this machine's file system, standing in for
an NFS), and runs the job from its own copy of the working directory, as `ray job submit` unpacks it. Asserted: a
relative path and a path on one node's own disk are refused before any actor starts, naming the key and the node;
the run (Qwen2.5-VL, observation images on) finishes, the ranks hold the same weights, the engines the learner's
after every sync, and a resumed run continues from the checkpoint; then the worker node is killed mid-run: the job
fails naming the lost rank and node, and a rerun with checkpoint.resume=auto on a rejoined worker finishes with every
step trained once. Needs root (ip netns, unshare); skips with the reason otherwise."""

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

import pytest

from embrl import checkpoint as ckpt
from tests.conftest import ROOT

pytestmark = [pytest.mark.ray, pytest.mark.slow, pytest.mark.long]  # 3 min: `make test-long` (and CI) runs it

HEAD_IP, WORKER_IP, PREFIX = "10.213.0.1", "10.213.0.2", 24
DASH = "http://127.0.0.1:8265"  # the head's job API, on loopback inside the head's namespace
STEP_SAMPLES = 16  # configs/test_cpu.yaml: rft.train_batch_size


def _ip(*args, check=True):
    p = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if check and p.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {p.stderr.strip()}")
    return p


def _kill_namespace(ns):
    """Kills every process inside the namespace: Ray's daemons, workers, the job driver."""
    for _ in range(3):
        pids = _ip("netns", "pids", ns, check=False).stdout.split()
        if not pids:
            break
        for pid in pids:
            try:
                os.kill(int(pid), 9)
            except (ProcessLookupError, ValueError):
                pass
        time.sleep(0.5)


class Cluster:
    def __init__(self, head_ns, worker_ns, tmp):
        self.head_ns, self.worker_ns, self.tmp = head_ns, worker_ns, tmp
        # one HOME for both nodes and the submitting client: the token start_head.sh makes in ~/.ray/auth_token is
        # then "copied" to the worker as the README says, without touching this machine's own ~/.ray
        self.home = os.path.join(tmp, "home")
        os.makedirs(self.home)
        bindir = os.path.dirname(os.path.abspath(sys.executable))
        drop = ("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "RAY_ADDRESS", "RAY_AUTH_TOKEN", "RAY_AUTH_TOKEN_PATH", "RAY_AUTH_MODE")
        self.env = {k: v for k, v in os.environ.items() if k not in drop}
        self.env.update(PATH=f"{bindir}:{os.environ.get('PATH', '')}", HOME=self.home, RAY_USAGE_STATS_ENABLED="0",
                        # two nodes and their actors on 2 cores can starve a raylet's health checks past Ray's default
                        # 15 s (seen once in a full-suite run: the live worker marked dead); 60 s, and a killed node is
                        # still declared dead well inside the test's waits
                        RAY_health_check_failure_threshold="20")
        self.workers = 0
        self.ray_tmp = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # Ray's socket paths must stay under 108 bytes
        self.node_disk = os.path.join(tmp, "node_disk")  # each node mounts its own tmpfs here: a disk the other lacks
        os.makedirs(self.node_disk)

    def run(self, ns, cmd, timeout=300, **env):
        return subprocess.run(["ip", "netns", "exec", ns, *cmd], cwd=ROOT, env=dict(self.env, **env), capture_output=True,
                              text=True, timeout=timeout)

    def _own_disk(self, script):
        """The node's Ray processes in a mount namespace of their own, with a private tmpfs on node_disk."""
        return ["unshare", "--mount", "--propagation", "private", "bash", "-c",
                f"mount -t tmpfs embrl-node-disk {self.node_disk} && exec bash {script}"]

    def start_head(self):
        p = self.run(self.head_ns, self._own_disk("launch/start_head.sh"), NODE_IP=HEAD_IP, NUM_CPUS="3",
                     TEMP_DIR=os.path.join(self.ray_tmp, "h"))
        assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
        token = os.path.join(self.home, ".ray", "auth_token")
        assert "made a Ray auth token" in p.stdout and os.stat(token).st_mode & 0o077 == 0  # private to its owner

    def start_worker(self):
        self.workers += 1  # a rejoining worker gets fresh session files
        p = self.run(self.worker_ns, self._own_disk("launch/start_worker.sh"), HEAD=f"{HEAD_IP}:6379", NODE_IP=WORKER_IP,
                     NUM_CPUS="2", TEMP_DIR=os.path.join(self.ray_tmp, f"w{self.workers}"))
        assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]

    def submit(self, out, *overrides, wait=True, timeout=400):
        """`embrl submit` from the head node, as the README tells users."""
        args = [sys.executable, "-m", "launch.cli", "submit", "--address", DASH, "--timeout", str(timeout - 30),
                "--config", "configs/test_cpu.yaml", f"model.path={self.tmp}/model", f"data.dataset_dir={self.tmp}/data",
                f"logging.output_dir={out}", "learner.num_nodes=2", "resources.actor_num_cpus=1", "resources.ray_address=auto",
                "checkpoint.save_steps=1", "checkpoint.max_keep=10", "logging.progress_bar=false", "rollout.start_timeout_s=90",
                # a vision-language model with the observation images: every node reads them from the shared dataset
                "model.kind=qwen2_5_vl", "data.render_observations=true", "model.image_max_pixels=12544", *overrides]
        if not wait:
            args.insert(4, "--no-wait")
        return self.run(self.head_ns, args, timeout=timeout)

    def wait_job(self, job_id, timeout=240):
        """Polls the job API until the job ends; returns (status, logs)."""
        code = ("import sys, time\nfrom ray.job_submission import JobSubmissionClient\n"
                f"c = JobSubmissionClient({DASH!r}); t = time.time()\n"
                f"while str(c.get_job_status({job_id!r})).split('.')[-1] not in ('SUCCEEDED', 'FAILED', 'STOPPED') "
                f"and time.time() - t < {timeout}:\n    time.sleep(1)\n"
                f"print('STATUS', str(c.get_job_status({job_id!r})).split('.')[-1]); print(c.get_job_logs({job_id!r}))\n")
        p = self.run(self.head_ns, [sys.executable, "-c", code], timeout=timeout + 60)
        assert p.returncode == 0, p.stderr[-3000:]
        first, _, logs = p.stdout.partition("\n")
        return first.split()[-1], logs


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    if shutil.which("ip") is None:
        pytest.skip("`ip` (iproute2) is missing: `apt-get install -y iproute2` (.ci/run does it as root)")
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root (`ip netns add`)")
    tag = f"{os.getpid() % 100000}"
    head_ns, worker_ns = f"embrl{tag}a", f"embrl{tag}b"
    made, c = [], None
    try:
        p = _ip("netns", "add", head_ns, check=False)
        if p.returncode != 0:
            pytest.skip(f"the sandbox refuses network namespaces: `ip netns add` says {p.stderr.strip()!r}")
        made.append(head_ns)
        _ip("netns", "add", worker_ns)
        made.append(worker_ns)
        # the veth pair is created in the root namespace and both ends moved out at once: nothing stays behind here
        p = _ip("link", "add", f"ve{tag}a", "type", "veth", "peer", "name", f"ve{tag}b", check=False)
        if p.returncode != 0:
            pytest.skip(f"the sandbox refuses veth pairs: `ip link add ... type veth` says {p.stderr.strip()!r}")
        for ns, dev, addr in ((head_ns, f"ve{tag}a", HEAD_IP), (worker_ns, f"ve{tag}b", WORKER_IP)):
            _ip("link", "set", dev, "netns", ns)
            _ip("-n", ns, "addr", "add", f"{addr}/{PREFIX}", "dev", dev)
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("-n", ns, "link", "set", dev, "up")
            routes = _ip("-n", ns, "route").stdout
            assert "default" not in routes and routes.strip().startswith(f"10.213.0.0/{PREFIX}"), routes  # no way out
        c = Cluster(head_ns, worker_ns, str(tmp_path_factory.mktemp("two_nodes")))
        t = time.time()
        c.start_head()
        c.start_worker()
        c.startup_s = time.time() - t
        yield c
    finally:
        for ns in made:
            _kill_namespace(ns)
            _ip("netns", "del", ns, check=False)
        _ip("link", "del", f"ve{tag}a", check=False)  # only there if setup failed before moving it (deletes the pair)
        if c is not None:
            shutil.rmtree(c.ray_tmp, ignore_errors=True)
        assert not {head_ns, worker_ns} & set(_ip("netns", "list", check=False).stdout.split())


def _metrics(out):
    with open(os.path.join(out, "metrics.jsonl")) as f:
        return [json.loads(line) for line in f if line.strip()]


def _placement(logs):
    line = next(ln for ln in logs.splitlines() if ln.startswith("placement: "))
    where = dict(part.rsplit(" on ", 1) for part in line[len("placement: "):].split(", "))
    return where


def _rank_models(ck):
    import torch

    return [torch.load(os.path.join(ck, f"learner_rank{r}.pt"), weights_only=False)["model"] for r in (0, 1)]


def _driver_state(ck):
    with open(os.path.join(ck, "driver_state.json")) as f:
        return json.load(f)


def test_paths_a_node_cannot_see_are_refused_before_anything_starts(cluster):
    """A relative path resolves in each node's own working directory; an absolute one on the head's own disk is not
    on the worker's. Both stop the job at the driver's start, naming the key (and the node)."""
    for out, says in ((os.path.join("runs", "two_node"), "give 'logging.output_dir' (runs/two_node), 'checkpoint.save_dir'"),
                      (os.path.join(cluster.node_disk, "run"), f"node {WORKER_IP} does not see 'logging.output_dir'")):
        p = cluster.submit(out, "rft.max_steps=1", timeout=240)
        text = p.stdout + p.stderr
        assert p.returncode != 0 and says in text, text[-4000:]
        assert "placement: " not in text  # no engine or learner rank started


@pytest.fixture(scope="module")
def first_run(cluster):
    out = os.path.join(cluster.tmp, "run")
    t = time.time()
    p = cluster.submit(out, "rft.max_steps=3")
    return {"out": out, "proc": p, "seconds": time.time() - t}


def test_a_run_spread_over_two_nodes_trains_in_step(cluster, first_run):
    import torch

    p = first_run["proc"]
    assert p.returncode == 0 and "SUCCEEDED" in p.stdout, (p.stdout[-4000:], p.stderr[-2000:])
    where = _placement(p.stdout)
    # one engine and one learner rank per node: the gloo all-reduce and the weight sync crossed the veth pair
    assert {where["rollout engine 0"], where["rollout engine 1"]} == {HEAD_IP, WORKER_IP}
    assert {where["learner rank 0"], where["learner rank 1"]} == {HEAD_IP, WORKER_IP}
    rows = _metrics(first_run["out"])
    assert [r["step"] for r in rows] == [1, 2, 3]
    assert all(r["sync/learner_ranks_agree"] == 1.0 and r["sync/engines_match_learner"] == 1.0 for r in rows)
    root = os.path.join(first_run["out"], "checkpoints")
    assert [s for s, _ in ckpt.list_complete(root)] == [1, 2, 3]
    first, last = _rank_models(os.path.join(root, "step_000001")), _rank_models(os.path.join(root, "step_000003"))
    for m in (first, last):
        assert m[0].keys() == m[1].keys() and all(torch.equal(m[0][k], m[1][k]) for k in m[0])  # the ranks agree
    assert any(not torch.equal(first[0][k], last[0][k]) for k in first[0])  # ...and trained
    assert _driver_state(os.path.join(root, "step_000003"))["counters"]["samples_trained"] == 3 * STEP_SAMPLES
    print(f"two-node cluster up in {cluster.startup_s:.1f} s; 3-step run (dataset and tiny model built) {first_run['seconds']:.1f} s")


def test_worker_node_lost_mid_run_stops_naming_it_and_resume_trains_each_step_once(cluster, first_run):
    assert first_run["proc"].returncode == 0, "the first run failed: nothing to resume"
    out, total = first_run["out"], 6
    root = os.path.join(out, "checkpoints")
    t = time.time()
    # resumes at step 3; slow engines (0.5 s a call) so that the kill below lands while the run is busy
    p = cluster.submit(out, f"rft.max_steps={total}", "checkpoint.resume=auto", "rollout.mock.latency_base_s=0.5", wait=False)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    job = p.stdout.split("submitted job ")[1].split()[0]
    deadline = time.time() + 240
    while not os.path.exists(os.path.join(root, "step_000004", ckpt.COMPLETE)):
        assert time.time() < deadline, "the resumed run wrote no step-4 checkpoint"
        time.sleep(0.3)
    _kill_namespace(cluster.worker_ns)  # the worker node dies: raylet, object store, its engine and learner rank
    killed = time.time()
    status, logs = cluster.wait_job(job)
    lost_after = time.time() - killed
    assert status == "FAILED", logs[-4000:]
    where = _placement(logs)
    lost_rank = next(r for r in (0, 1) if where[f"learner rank {r}"] == WORKER_IP)
    error = [ln for ln in logs.splitlines() if ln.startswith("error: LearnerLost: ")]  # the CLI's one-line error, no traceback
    assert error and f"learner rank {lost_rank} (node {WORKER_IP})" in error[-1], logs[-4000:]
    assert "checkpoint.resume=auto" in error[-1] and "raise LearnerLost" not in logs
    print(error[-1])
    rows = _metrics(out)
    assert rows[3]["step"] == 4  # the second run went on from step 3's checkpoint, not from scratch
    done = [s for s, _ in ckpt.list_complete(root)]
    assert done[:4] == [1, 2, 3, 4] and done[-1] < total  # only complete checkpoints, and the run did not finish

    cluster.start_worker()  # the node comes back; the rerun continues from the last complete checkpoint
    p = cluster.submit(out, f"rft.max_steps={total}", "checkpoint.resume=auto")
    assert p.returncode == 0 and "SUCCEEDED" in p.stdout, (p.stdout[-4000:], p.stderr[-2000:])
    state = _driver_state(os.path.join(root, f"step_{total:06d}"))
    # every step's samples counted once: a step after the last checkpoint is redone from it, never added twice
    assert state["step"] == total and state["counters"]["samples_trained"] == total * STEP_SAMPLES
    assert state["counters"]["groups_trained"] * 4 == total * STEP_SAMPLES
    rows = _metrics(out)
    resumed_from = done[-1]
    tail = [r["step"] for r in rows if r["step"] > resumed_from][-(total - resumed_from):]
    assert tail == list(range(resumed_from + 1, total + 1))
    m = _rank_models(os.path.join(root, f"step_{total:06d}"))
    import torch

    assert all(torch.equal(m[0][k], m[1][k]) for k in m[0])
    print(f"worker killed after step 4's checkpoint; job FAILED {lost_after:.1f} s later; resume to step {total} "
          f"finished; this test {time.time() - t:.1f} s")

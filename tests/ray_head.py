"""Stopping one Ray cluster a test started with `ray start`, and only that one: `ray stop --force` kills every Ray
process on the machine, including the test session's own cluster (whose driver, pytest itself, then dies with it)
and any cluster of the user's."""

import psutil


def stop_cluster(temp_dir: str, gcs_port: int, timeout: float = 30.0) -> int:
    """Terminates the processes started for the cluster under `temp_dir` whose GCS listens on `gcs_port` (GCS,
    raylet, monitors and dashboard name the temp dir, Ray's client server names the GCS address) and everything they
    started (workers, agents); SIGKILL after `timeout`. Returns how many processes it stopped."""
    port = f":{gcs_port}"
    roots = []
    for p in psutil.process_iter(["cmdline"]):
        args = p.info["cmdline"] or []
        if any(temp_dir in a for a in args) or (any("ray" in a for a in args[:3]) and any(a.endswith(port) for a in args)):
            roots.append(p)
    procs = {p.pid: p for p in roots}
    for p in roots:
        try:
            procs.update({c.pid: c for c in p.children(recursive=True)})
        except psutil.NoSuchProcess:
            pass
    for p in procs.values():
        try:
            p.terminate()
        except psutil.NoSuchProcess:
            pass
    _, alive = psutil.wait_procs(list(procs.values()), timeout=timeout)
    for p in alive:
        try:
            p.kill()
        except psutil.NoSuchProcess:
            pass
    return len(procs)

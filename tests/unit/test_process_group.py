"""Rank 0's rendezvous store listens on the address it announces, not on every interface."""

import multiprocessing as mp
import os
import socket
import time

from embrl.learner.process_group import init_process_group
from tests.listening import listening


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rank(rank, port, q, done):
    import torch
    import torch.distributed as dist

    init_process_group("gloo", "127.0.0.1", port, rank, 2)
    t = torch.tensor([rank + 1.0])
    dist.all_reduce(t)
    q.put((os.getpid(), float(t)))
    done.wait(30)
    dist.destroy_process_group()


def test_gloo_group_listens_on_the_announced_address_only():
    ctx = mp.get_context("spawn")
    q, done = ctx.Queue(), ctx.Event()
    port = _free_port()
    procs = [ctx.Process(target=_rank, args=(r, port, q, done)) for r in range(2)]
    for pr in procs:
        pr.start()
    try:
        got = [q.get(timeout=120) for _ in procs]
        time.sleep(0.2)
        socks = listening([pid for pid, _ in got])
    finally:
        done.set()
        for pr in procs:
            pr.join(30)
    assert [s for _, s in got] == [3.0, 3.0]  # the group works: 1 + 2 on both ranks
    assert any(port == p for _, p, _, _ in socks), socks  # the store
    assert {a for a, _, _, _ in socks} == {"127.0.0.1"}, socks

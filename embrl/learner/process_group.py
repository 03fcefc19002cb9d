"""The learner ranks' torch.distributed group, with rank 0's rendezvous store bound to the address it announces.

`init_method="tcp://HOST:PORT"` makes rank 0's TCPStore listen on every interface whatever HOST is; handing the
store a socket already bound to HOST keeps a local run on loopback and a cluster run on its node's address.
"""

from __future__ import annotations

import socket


def bound_store(host: str, port: int, world_size: int, is_master: bool, timeout):
    """A TCPStore whose master listens on `host` only (the learner group's and the weight-sync group's rendezvous)."""
    import torch.distributed as dist

    if is_master:
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, port))
        sock.listen(max(world_size, 16))
        return dist.TCPStore(host, port, world_size, True, timeout, master_listen_fd=sock.detach(), wait_for_workers=False)
    return dist.TCPStore(host, port, world_size, False, timeout)


def init_process_group(backend: str, host: str, port: int, rank: int, world_size: int) -> None:
    import torch.distributed as dist

    timeout = dist.constants.default_pg_timeout
    store = bound_store(host, port, world_size, rank == 0, timeout)
    dist.init_process_group(backend, store=store, rank=rank, world_size=world_size, timeout=timeout)

"""Returning freed memory to the OS. After an in-process SFT the driver's heap keeps the learner's freed activations
(glibc does not give back a fragmented heap): in `make repro-smol` the driver still held 10 GB after SFT and SFT->SFT,
and the RFT actors it then started were killed for memory (24 GB machine)."""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os


def rss_bytes() -> int:
    """This process's resident set size (Linux), or -1 where /proc is absent."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:
        return -1


def trim_heap() -> bool:
    """Collect garbage and hand the heap's free pages back (glibc `malloc_trim`); False where libc has none."""
    gc.collect()
    name = ctypes.util.find_library("c")
    if not name:
        return False
    libc = ctypes.CDLL(name)
    if not hasattr(libc, "malloc_trim"):
        return False
    libc.malloc_trim(0)
    return True

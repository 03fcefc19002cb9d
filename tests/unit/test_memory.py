import pytest
import torch

from embrl.memory import rss_bytes, trim_heap


def test_trim_heap_returns_a_fragmented_heaps_free_pages():
    """Freed tensors between live ones stay resident (free cannot shrink the heap past them); trim_heap hands their
    pages back, as after an in-process SFT whose learner is gone."""
    if rss_bytes() < 0:
        pytest.skip("no /proc/self/statm")
    torch.set_num_threads(1)
    chunks = [torch.ones(8192) for _ in range(8000)]  # 32 KB each (heap, below glibc's mmap threshold): 256 MB
    kept = chunks[::16]  # every 16th stays alive, pinning the heap above the freed ones
    del chunks
    freed = rss_bytes()
    assert trim_heap() is True
    after = rss_bytes()
    assert freed - after > 150 * 2**20, (freed, after)
    assert all(float(t[0]) == 1.0 for t in kept)  # the live tensors are untouched

"""``mardpg_train.malloc.retain_freed_memory``: freed blocks are reused instead of being
faulted in again. Each case runs in a fresh interpreter, so the allocator starts at glibc's
defaults and the test process's own is untouched."""

from __future__ import annotations

import subprocess
import sys

import pytest

pytestmark = pytest.mark.unit

# malloc, touch and free a 64 MB block 10 times (as torch's CPU allocator does);
# print the minor page faults per round
PROBE = """
import ctypes, resource, sys
from mardpg_train.malloc import retain_freed_memory
took = retain_freed_memory() if sys.argv[1] == "retain" else None
libc = ctypes.CDLL(None)
libc.malloc.restype, libc.free.argtypes = ctypes.c_void_p, (ctypes.c_void_p,)
def block():
    p = libc.malloc(64 << 20)
    ctypes.memset(p, 1, 64 << 20)
    libc.free(p)
block()  # warm-up: the heap reaches its high-water mark
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    block()
print(took, (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) // 10)
"""


def _faults(mode: str) -> tuple[str, int]:
    out = subprocess.run(
        [sys.executable, "-c", PROBE, mode], capture_output=True, text=True, check=True
    ).stdout.split()
    return out[0], int(out[1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_retained_memory_is_reused_instead_of_faulted_in_again():
    _, default = _faults("glibc")
    took, retained = _faults("retain")
    assert took == "True"
    # 64 MB is 16 384 pages of 4 KB: under the defaults each round maps and faults them in
    assert default >= 16_000, default
    assert retained < 200, retained

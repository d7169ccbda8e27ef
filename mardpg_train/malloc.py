"""Keep freed heap memory in the process instead of handing it back to the kernel (glibc).

A learner update allocates and frees the same few hundred MB of tensors every time. Under
glibc's defaults the large blocks are mmap'ed and unmapped per allocation and the heap top is
trimmed, so every update faults its pages in again: about 80 000 minor page faults and 0.3 s
of kernel time per update at the default size (`mardpg bench train --malloc glibc`), a third
of the update. ``retain_freed_memory`` sets ``M_MMAP_MAX`` to 0 (every block from the heap,
which glibc can reuse) and raises ``M_TRIM_THRESHOLD`` so the heap keeps its high-water
mark; the faults fall to a few hundred per update. It is what the environment variable
``GLIBC_TUNABLES=glibc.malloc.mmap_max=0:glibc.malloc.trim_threshold=1073741824`` does, set
from inside the process so that ``mardpg train`` needs no wrapper. The arithmetic is
untouched: the same run gives the same numbers either way. The price is that the process
holds its peak heap until it exits.
"""

from __future__ import annotations

import ctypes
import sys

M_TRIM_THRESHOLD = -1  # malloc.h
M_MMAP_MAX = -4
TRIM_THRESHOLD = 1 << 30  # bytes of free heap top kept before glibc trims it


def _glibc():
    if not sys.platform.startswith("linux"):
        return None
    libc = ctypes.CDLL(None)
    if not hasattr(libc, "gnu_get_libc_version"):  # musl and others: their own allocator
        return None
    return libc


def retain_freed_memory() -> bool:
    """Apply the settings to this process's allocator; True when glibc took both, False on
    another C library (nothing changed)."""
    libc = _glibc()
    if libc is None:
        return False
    libc.mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    return bool(libc.mallopt(M_MMAP_MAX, 0)) and bool(
        libc.mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD)
    )

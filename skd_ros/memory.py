"""Keep freed memory in the process for the next scan: no page faults on its temporaries.

A scan's tensors are a few MB each. glibc serves such blocks from fresh ``mmap`` pages, or
returns a freed heap top to the system, so every scan pays the kernel's page faults and
zeroing again (on a 2-core machine a third of a scan's time). Raising the mmap and trim
thresholds keeps the freed blocks for reuse; the process keeps its peak working set instead.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

_M_TRIM_THRESHOLD = -1  # glibc's mallopt parameters (malloc.h)
_M_MMAP_THRESHOLD = -3
_MMAP_THRESHOLD_MAX = 32 << 20  # glibc's ceiling on 64-bit systems
_TRIM_THRESHOLD = 1 << 30


@functools.cache  # process-wide and idempotent: once is enough
def keep_freed_memory() -> bool:
    """Set glibc's thresholds (blocks up to 32 MB from the heap, kept up to 1 GB free).

    Returns False where the C library is not glibc (nothing changed).
    """
    try:
        libc = ctypes.CDLL(ctypes.util.find_library('c'))
        mallopt = libc.mallopt
    except (OSError, AttributeError, TypeError):
        return False
    mmap = mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_MAX)
    return bool(mmap and mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD))

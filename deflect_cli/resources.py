"""Will a run fit in memory? The particle filter's working set, estimated before it is allocated.

:func:`check_particles_fit` refuses a ``filter.particles`` whose arrays cannot fit in the memory
this process may use (MemAvailable, capped by a cgroup limit and ``RLIMIT_AS``), with the
estimate in the message, instead of a ``MemoryError`` (or the kernel's OOM killer) minutes later.

The estimate, in float64 words per particle, follows :class:`deflect_cli.filter.ParticleFilter`
and :class:`deflect_cli.kinematics.BatchedFK`: the state and its spare copy and the θ scratch
(3m), the system noise draws (m), the static errors the offset state carries (a compliance and
a play error per joint at most, each in the state, its spare copy and its draws: 4 per row,
8m), the FK work arrays (7 per chain joint plus the root) and the
frames' positions and orientations (7 per frame), one log-likelihood row per term, weights and
log weights, the summary's and the resampler's scratch (about 6): then doubled for numpy's
temporaries. It is an estimate of the filter alone; reading the recording is not counted.
"""

from __future__ import annotations

import os
import resource
from pathlib import Path
from typing import Any

from deflect_cli.errors import ConfigError

__all__ = ["available_bytes", "check_particles_fit", "filter_bytes", "map_large_blocks",
           "release_freed_memory"]

#: numpy temporaries and fragmentation on top of the arrays the filter holds
SAFETY = 2.0


def filter_bytes(particles: int, m: int, frames: int, terms: int,
                 chain_joints: int | None = None) -> int:
    """Estimated bytes of the filter's working set (see the module docstring).

    particles : N; m : state joints; frames : frames the terms read; terms : likelihood terms;
    chain_joints : joints on the FK chains (default: m + frames, a bound for serial arms)
    """
    chain = m + frames if chain_joints is None else chain_joints
    words = 3 * m + m + 8 * m + 7 * (chain + 1) + 7 * frames + terms + 2 + 6
    return int(SAFETY * 8 * words * max(int(particles), 0))


def _read_int(path: str) -> int | None:
    try:
        text = Path(path).read_text().strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None


def available_bytes() -> int | None:
    """Memory this process may still allocate: MemAvailable, capped by the cgroup's limit (less
    its usage) and by RLIMIT_AS; None where none of them is known."""
    limits: list[int] = []
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                limits.append(int(line.split()[1]) * 1024)
                break
    except (OSError, ValueError, IndexError):
        pass
    cg_max = _read_int("/sys/fs/cgroup/memory.max")  # cgroup v2 ("max" when unlimited)
    cg_cur = _read_int("/sys/fs/cgroup/memory.current")
    if cg_max is None:  # cgroup v1
        cg_max = _read_int("/sys/fs/cgroup/memory/memory.limit_in_bytes")
        cg_cur = _read_int("/sys/fs/cgroup/memory/memory.usage_in_bytes")
    if cg_max is not None and cg_max < 1 << 60:
        limits.append(max(cg_max - (cg_cur or 0), 0))
    try:
        soft, _hard = resource.getrlimit(resource.RLIMIT_AS)
    except (OSError, ValueError):
        soft = resource.RLIM_INFINITY
    if soft != resource.RLIM_INFINITY:
        limits.append(max(int(soft) - _vm_size(), 0))
    return min(limits) if limits else None


def _vm_size() -> int:
    try:
        for line in Path(f"/proc/{os.getpid()}/status").read_text().splitlines():
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return 0


def release_freed_memory() -> bool:
    """Hand the memory that malloc holds free back to the system (glibc's ``malloc_trim``);
    False where there is no such call (another C library).

    Why: reading a recording and its attitude stages frees tens of MB of temporaries, which
    glibc keeps (its mmap threshold rises to the size of the largest block freed, so later
    blocks come from the heap and stay there); a run whose kernels and filter come next then
    peaks that much higher. Dask's workers trim for the same reason. ``deflect run`` trims after
    reading and after filtering: peak RSS on a 20-minute recording 372 -> 361 MB, on the
    5-minute one of bench_run.py 304 -> 302 MiB (farm-bench medians)."""
    trim = _libc("malloc_trim")
    if trim is None:
        return False
    trim(0)
    return True


#: :func:`map_large_blocks`' threshold: blocks of this size or more are mapped apart
MMAP_THRESHOLD = 1 << 20


def map_large_blocks(threshold: int = MMAP_THRESHOLD) -> bool:
    """Have malloc map every block of ``threshold`` bytes or more on its own, and unmap it when
    freed (glibc's ``mallopt(M_MMAP_THRESHOLD)``, which also ends glibc's raising of that
    threshold); False where there is no such call (another C library). For the console
    script: a process-wide policy, not a library's to set.

    Why: glibc raises its threshold to the largest block freed so far (up to 32 MB), so after
    the reader's first large temporaries every numpy array of up to that size comes from the
    heap, and the heap keeps the pages of whichever of them die between long-lived small
    objects (estimate.mcap's writer, a MB chunk at a time, left 12 MB resident on a 5-minute
    recording). Measured on that recording's run (farm-bench, 7 runs): peak RSS 300.7 ->
    292.5 MB, wall 0.99x, 0.1 s more system time (fresh pages); 256 KiB: 292 MB, 1.08x wall,
    +0.23 s system; 4 MiB: 294.5 MB."""
    mallopt = _libc("mallopt")
    return mallopt is not None and bool(mallopt(-3, int(threshold)))  # M_MMAP_THRESHOLD


def _libc(name: str) -> Any:
    """The C library's function ``name`` (through ctypes), or None where it has none."""
    import ctypes

    try:
        return getattr(ctypes.CDLL(None), name)
    except (OSError, AttributeError):
        return None


def _gib(n: float) -> str:
    return f"{n / 2**30:.1f} GiB" if n >= 2**30 else f"{n / 2**20:.0f} MiB"


def check_particles_fit(particles: int, m: int, frames: int, terms: int,
                        chain_joints: int | None = None, available: int | None = None) -> int:
    """Refuse a particle count whose filter cannot fit in memory; return the estimate (bytes).

    Parameters
    ----------
    particles, m, frames, terms, chain_joints : as :func:`filter_bytes`
    available : bytes that may be allocated (default :func:`available_bytes`; unknown: no
        check)

    Raises
    ------
    ConfigError
        ``filter.particles: N particles need about X, more than the Y available; at most about
        K fit``
    """
    need = filter_bytes(particles, m, frames, terms, chain_joints)
    have = available_bytes() if available is None else available
    if have is not None and need > have:
        per = max(filter_bytes(1, m, frames, terms, chain_joints), 1)
        fit = have // per
        raise ConfigError(
            f"filter.particles: {particles} particles need about {_gib(need)} of memory "
            f"({m} joints, {frames} frames, {terms} terms), more than the {_gib(have)} "
            f"available; at most about {fit} fit: lower filter.particles"
        )
    return need

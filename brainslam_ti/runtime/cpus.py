"""The number of CPUs this process may use: its affinity mask, capped by a cgroup CPU quota.

`os.cpu_count()` counts the machine's cores; a container or a batch job (SLURM, Kubernetes) gets fewer, through
the affinity mask (`taskset`, cpusets) or a CFS quota (cgroup v2 `cpu.max`, v1 `cpu.cfs_quota_us` /
`cpu.cfs_period_us`). The quota is read for the process's own cgroup (`/proc/self/cgroup`) and every cgroup
above it up to the root, since each one caps those below it: the smallest is the limit. A file that is absent or
unreadable sets no limit. macOS has no `os.sched_getaffinity`: there the core count is the answer.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

#: Filesystem root under which /proc/self/cgroup and /sys/fs/cgroup are read (a parameter for tests).
FS_ROOT = Path("/")
#: Mount points, under /sys/fs/cgroup, of the cgroup v1 hierarchy holding the cpu controller.
V1_MOUNTS = ("cpu,cpuacct", "cpu")


def _affinity() -> int:
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def own_cgroups(root: Path = FS_ROOT) -> tuple[str, str]:
    """This process's cgroup v2 path (the '0::PATH' line) and cgroup v1 path of the cpu controller (a line
    whose controllers include 'cpu') from root/proc/self/cgroup; '/' for either it does not name or cannot read."""
    v2 = v1 = "/"
    try:
        lines = (root / "proc" / "self" / "cgroup").read_text().splitlines()
    except (OSError, UnicodeDecodeError):
        return v2, v1
    for line in lines:
        hierarchy, _, rest = line.partition(":")
        controllers, sep, path = rest.partition(":")
        if not sep or not path.startswith("/"):
            continue
        if hierarchy == "0" and controllers == "":
            v2 = path
        elif "cpu" in controllers.split(","):
            v1 = path
    return v2, v1


def _up_to_root(base: Path, path: str) -> list[Path]:
    """The directory of cgroup `path` under the mount `base` and each one above it, up to `base`."""
    parts = [p for p in path.split("/") if p not in ("", ".", "..")]
    return [base.joinpath(*parts[:i]) for i in range(len(parts), -1, -1)]


def _read_quota(quota_path: Path, period_path: Path | None) -> float | None:
    """CPUs of one cgroup's quota (v2 'QUOTA PERIOD' in quota_path when period_path is None, else the v1 pair);
    None for no limit ('max', v1's -1) or a file that is absent, unreadable or malformed."""
    try:
        if period_path is None:
            quota, period = quota_path.read_text().split()[:2]
        else:
            quota, period = quota_path.read_text().strip(), period_path.read_text().strip()
        if quota == "max":
            return None
        quota_us, period_us = int(quota), int(period)
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    if quota_us <= 0 or period_us <= 0:
        return None
    return quota_us / period_us


def cgroup_quota(root: Path = FS_ROOT) -> float | None:
    """CPUs granted by the cgroup CPU quota (quota / period, may be fractional): the smallest over the process's
    own cgroup and those above it, v2 and v1; None when unlimited or absent. root: the filesystem root."""
    cgroup = root / "sys" / "fs" / "cgroup"
    v2, v1 = own_cgroups(root)
    quotas = [_read_quota(d / "cpu.max", None) for d in _up_to_root(cgroup, v2)]
    for mount in V1_MOUNTS:
        quotas += [_read_quota(d / "cpu.cfs_quota_us", d / "cpu.cfs_period_us") for d in _up_to_root(cgroup / mount, v1)]
    limits = [q for q in quotas if q is not None]
    return min(limits) if limits else None


def usable_cpus(root: Path = FS_ROOT) -> int:
    """CPUs this process may use: the affinity mask's size, capped by the cgroup quota rounded up; at least 1.
    root: the filesystem root the cgroup files are read under."""
    n = _affinity()
    quota = cgroup_quota(root)
    if quota is not None:
        n = min(n, math.ceil(quota))
    return max(1, n)

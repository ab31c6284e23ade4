"""What this process may use: CPUs (affinity mask, cgroup CPU quota) and memory (RAM, cgroup
limit, ``ulimit -v``). The available RAM is read on Linux, macOS and Windows; the other
limits are Linux's (and ``ulimit -v`` any Unix's).

A cgroup limit set on any ancestor of the process's own cgroup applies to it: a Slurm job's or
a systemd service's group sits several levels below the root, and its limit is often set on a
parent. Both are read from the process's group up to the root, for cgroup v2 and v1.
"""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
from collections.abc import Callable
from functools import cache
from pathlib import Path

#: Where the cgroup hierarchies are mounted, and the file naming this process's groups.
CGROUP_ROOT = Path("/sys/fs/cgroup")
PROC_CGROUP = Path("/proc/self/cgroup")

#: (cgroup v2 file(s), cgroup v1 controller and file(s)) of each limit.
CPU_QUOTA_FILES = {"v2": ("cpu.max",), "v1": ("cpu", "cpu.cfs_quota_us", "cpu.cfs_period_us")}
MEMORY_FILES = {"v2": ("memory.max", "memory.current"),
                "v1": ("memory", "memory.limit_in_bytes", "memory.usage_in_bytes")}
#: A v1 memory limit at or above this is the kernel's "no limit" (2**63 rounded to pages).
NO_LIMIT_BYTES = 2**60


def cgroup_folders(controller: str) -> tuple[str, list[Path]]:
    """("v2" or "v1", the folders of this process's cgroup and of its ancestors, deepest
    first) for a v1 ``controller`` (e.g. "memory"); v2 where the unified hierarchy is mounted
    at ``CGROUP_ROOT``. Only folders that exist: inside a container without its own cgroup
    namespace the group's path is the host's, and the container sees its group as the root."""
    try:
        lines = PROC_CGROUP.read_text().splitlines()
    except OSError:
        lines = []
    groups = {}
    for line in lines:  # "hierarchy-id:controller,controller:/path"
        parts = line.split(":", 2)
        if len(parts) == 3:
            for name in parts[1].split(",") if parts[1] else [""]:
                groups[name] = parts[2]
    if (CGROUP_ROOT / "cgroup.controllers").is_file():
        version, root, path = "v2", CGROUP_ROOT, groups.get("", "/")
    else:
        version, root, path = "v1", CGROUP_ROOT / controller, groups.get(controller, "/")
    folder = root / path.lstrip("/")
    chain = [folder, *folder.parents][:len(folder.relative_to(root).parts) + 1]  # up to the root
    return version, [f for f in chain if f.is_dir()]


def _smallest_on_path(files: dict[str, tuple[str, ...]], value: Callable[[int, int], float | None]) -> float | None:
    """The smallest ``value(first, second)`` over the cgroup folders, deepest first, whose
    limit files (``files``) hold two whole numbers, e.g. quota and period; None if no folder
    has a limit (``value`` None: "max", "-1" and v1's huge "no limit" say so)."""
    version, folders = cgroup_folders(files["v1"][0])
    names = files["v2"] if version == "v2" else files["v1"][1:]
    found = []
    for folder in folders:
        try:
            fields = [field for name in names for field in (folder / name).read_text().split()]
        except OSError:
            continue
        if len(fields) >= 2 and fields[0].isdigit() and fields[1].isdigit():
            v = value(int(fields[0]), int(fields[1]))
            if v is not None:
                found.append(v)
    return min(found) if found else None


def cgroup_cpu_quota() -> float | None:
    """The smallest CPU quota on the process's cgroup path, in CPUs (``docker --cpus``,
    Kubernetes limits); None without one."""
    return _smallest_on_path(CPU_QUOTA_FILES, lambda quota, period: quota / period if period > 0 else None)


def cgroup_memory_left_mb() -> float | None:
    """The least memory left under a limit on the process's cgroup path (limit less usage of
    that group), in MB; None without one."""
    return _smallest_on_path(MEMORY_FILES, lambda limit, usage: (limit - usage) / 2**20
                             if limit < NO_LIMIT_BYTES else None)


def usable_cpus() -> int:
    """CPUs this process may use, at least 1: its affinity mask (which taskset, Slurm and
    cpusets narrow), and the cgroup CPU quota rounded up."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        cpus = os.cpu_count() or 1
    quota = cgroup_cpu_quota()
    if quota is not None:
        cpus = min(cpus, math.ceil(quota))
    return max(1, cpus)


def available_mb() -> float | None:
    """Memory this process may still take, in MB: the least of the system's available memory
    (``system_available_mb``), the memory left under a cgroup limit, and the address-space limit
    (``ulimit -v``) less the address space in use. None where none of them can be read (no
    check)."""
    try:
        import resource  # Unix only
    except ImportError:
        resource = None
    limits: list[float] = []
    system = system_available_mb()
    if system is not None:
        limits.append(system)
    cgroup = cgroup_memory_left_mb()
    if cgroup is not None:
        limits.append(cgroup)
    soft, _ = resource.getrlimit(resource.RLIMIT_AS) if resource else (None, None)
    if soft is not None and soft != resource.RLIM_INFINITY:
        used = _read_kib("/proc/self/status", "VmSize:") or 0.0
        limits.append((soft / 1024 - used) / 1024)
    return min(limits) if limits else None


def system_available_mb() -> float | None:
    """RAM the system can give without swapping, in MB: Linux's ``MemAvailable``, the free and
    inactive pages of macOS (``vm_stat``; what psutil counts as available there), Windows'
    available physical memory (``GlobalMemoryStatusEx``); None where it cannot be read."""
    if sys.platform == "darwin":
        try:
            report = subprocess.run(["vm_stat"], capture_output=True, text=True, timeout=5, check=True).stdout
        except (OSError, subprocess.SubprocessError):
            return None
        return vm_stat_available_mb(report)
    if sys.platform == "win32":
        import ctypes

        return windows_available_mb(ctypes.windll.kernel32)
    kib = _read_kib("/proc/meminfo", "MemAvailable:")
    return kib / 1024 if kib is not None else None


def vm_stat_available_mb(report: str) -> float | None:
    """The free (speculative included) and inactive pages of a macOS ``vm_stat`` report, in MB,
    at the page size its first line names; None if the report lacks any of them."""
    size = re.search(r"page size of (\d+) bytes", report)
    pages = dict(re.findall(r"^Pages (free|inactive|speculative):\s+(\d+)\.?\s*$", report, re.MULTILINE))
    if size is None or len(pages) < 3:
        return None
    return sum(int(n) for n in pages.values()) * int(size.group(1)) / 2**20


def windows_available_mb(kernel32) -> float | None:
    """Windows' available physical memory in MB, from ``kernel32.GlobalMemoryStatusEx``
    (``ctypes.windll.kernel32``); None if the call fails."""
    import ctypes

    class MemoryStatus(ctypes.Structure):  # MEMORYSTATUSEX
        _fields_ = [("dwLength", ctypes.c_uint32), ("dwMemoryLoad", ctypes.c_uint32),
                    *((name, ctypes.c_ulonglong) for name in (
                        "ullTotalPhys", "ullAvailPhys", "ullTotalPageFile", "ullAvailPageFile", "ullTotalVirtual",
                        "ullAvailVirtual", "ullAvailExtendedVirtual"))]

    status = MemoryStatus()
    status.dwLength = ctypes.sizeof(MemoryStatus)
    if not kernel32.GlobalMemoryStatusEx(ctypes.byref(status)):
        return None
    return status.ullAvailPhys / 2**20


def _read_kib(path: str, field: str) -> float | None:
    try:
        with open(path) as lines:  # closed on return (left open, each memory check leaked a file handle)
            for line in lines:
                if line.startswith(field):
                    return float(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return None


@cache
def _cpuinfo_first() -> dict[str, str]:
    """The first value of each field of Linux's ``/proc/cpuinfo`` (its first CPU); empty where
    it cannot be read."""
    try:
        with open("/proc/cpuinfo") as f:
            lines = f.read().splitlines()
    except OSError:
        return {}
    fields: dict[str, str] = {}
    for line in lines:
        name, sep, value = line.partition(":")
        if sep:
            fields.setdefault(name.strip(), value.strip())
    return fields


def cpu_model_and_flags() -> tuple[str, tuple[str, ...]]:
    """The CPU's model name and its instruction-set flags, sorted, from Linux's ``/proc/cpuinfo``
    (``flags`` on x86, ``Features`` on Arm); empty where it cannot be read."""
    info = _cpuinfo_first()
    return info.get("model name", ""), tuple(sorted((info.get("flags") or info.get("Features", "")).split()))


def cpu_family_model() -> str:
    """``family F model M`` of an x86 CPU (decimal, from ``/proc/cpuinfo``), which tells its
    generation where a VM reports only "AMD EPYC" (family 25: Zen 3 or Zen 4, 26: Zen 5);
    empty elsewhere."""
    info = _cpuinfo_first()
    return f"family {info['cpu family']} model {info['model']}" if "cpu family" in info and "model" in info else ""


def release_freed_memory() -> None:
    """Hand back to the system the memory the C heap keeps after large blocks are freed (glibc's
    ``malloc_trim``), so that it does not add to the peak of what runs next; elsewhere nothing."""
    trim = _malloc_trim()
    if trim is not None:
        trim(0)


@cache
def _malloc_trim():
    """glibc's ``malloc_trim``, looked up once (``find_library`` may run ``ldconfig``); None elsewhere."""
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name).malloc_trim if name else None
    except (OSError, AttributeError):  # not glibc (musl, macOS, Windows)
        return None

"""Memory of the service's processes, from Linux's /proc: what worker recycling
(``VSPLAN_RECYCLE_MIB``), ``bench/service_limits.py`` and the reliability tests read.
Elsewhere every function answers None or nothing."""

from __future__ import annotations

import os
from pathlib import Path


def resident_mib(pid: int | None = None) -> float | None:
    """Resident memory (MiB) of ``pid`` (default: this process), or None."""
    try:
        with open(f"/proc/{'self' if pid is None else pid}/statm") as f:
            pages = int(f.read().split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def peak_mib(pid: int) -> float | None:
    """Peak resident memory (VmHWM, MiB) of ``pid``, or None (gone, or no /proc)."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    for line in text.splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return None


def descendants(pid: int) -> list[int]:
    """The processes below ``pid`` (for ``vsplan serve``: its workers, and multiprocessing's
    resource tracker)."""
    out, todo = [], [pid]
    while todo:
        parent = todo.pop()
        for stat in Path("/proc").glob("[0-9]*/stat"):
            try:
                ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
            if ppid == parent:
                out.append(int(stat.parent.name))
                todo.append(int(stat.parent.name))
    return out

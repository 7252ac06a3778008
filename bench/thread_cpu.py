"""CPU and wake-ups per thread of running processes, from ``/proc`` (issue 22: where a cell's
CPU goes, thread by thread).

The OS names every Python thread ``python``; with py-spy installed (``pip install py-spy``, not
a project dependency) each gets its Python name from ``py-spy dump``. Wake-ups are the
thread's voluntary context switches: on this VM each one costs CPU of its own, so a thread's
wake-ups a second say as much as its CPU share.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

__all__ = ["ThreadTimes", "print_threads", "python_names", "snapshot"]

_TICK = os.sysconf("SC_CLK_TCK")
_WAKES = re.compile(r"^voluntary_ctxt_switches:\s+(\d+)", re.M)
_DUMP = re.compile(r"^Thread (0x[0-9A-Fa-f]+|\d+) \(\w+\): \"([^\"]*)\"", re.M)


@dataclass(frozen=True)
class ThreadTimes:
    """One thread's OS name, CPU time (user + system, s) and voluntary context switches."""

    name: str
    cpu_s: float
    wakes: int


def snapshot(pid: int) -> dict[int, ThreadTimes]:
    """Every thread of ``pid`` now, by thread id (threads that exit meanwhile are left out)."""
    out: dict[int, ThreadTimes] = {}
    task = Path(f"/proc/{pid}/task")
    for tid in os.listdir(task) if task.exists() else []:
        try:
            stat = (task / tid / "stat").read_text()
            status = (task / tid / "status").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2 :].split()
        wakes = _WAKES.search(status)
        out[int(tid)] = ThreadTimes(
            stat[stat.index("(") + 1 : stat.rindex(")")],
            (int(fields[11]) + int(fields[12])) / _TICK,
            int(wakes.group(1)) if wakes else 0,
        )
    return out


def python_names(pid: int) -> dict[int, str]:
    """Python thread names by thread id, from ``py-spy dump``; empty without py-spy."""
    spy = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    if not Path(spy).exists():
        return {}
    try:
        dump = subprocess.run([spy, "dump", "-p", str(pid)], capture_output=True, text=True).stdout
    except OSError:
        return {}
    return {int(t, 16) if t.startswith("0x") else int(t): n for t, n in _DUMP.findall(dump)}


def print_threads(
    procs: dict[str, int],
    before: dict[str, dict[int, ThreadTimes]],
    after: dict[str, dict[int, ThreadTimes]],
    seconds: float,
    top: int = 6,
) -> None:
    """Each process's busiest threads over ``seconds``: share of a core and wake-ups a second."""
    for name, pid in procs.items():
        names = python_names(pid)
        rows = []
        for tid, end in after.get(name, {}).items():
            start = before.get(name, {}).get(tid)
            if start is not None:
                share = (end.cpu_s - start.cpu_s) / seconds
                rows.append((share, (end.wakes - start.wakes) / seconds, names.get(tid, end.name)))
        rows.sort(reverse=True)
        print(f"  {name}: {sum(r[0] for r in rows):.1%} in {len(rows)} threads")
        for share, wakes, thread in rows[:top]:
            if share >= 0.0005:
                print(f"      {share:6.1%}  {wakes:5.0f} wake-ups/s  {thread}")

"""What every benchmark does with its JSON report: print it, and write it atomically where asked."""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from pathlib import Path


def emit_report(report: dict, out: str | os.PathLike | None) -> None:
    """Print ``report`` as indented JSON; with ``out``, also write it there (folders created; written to a
    temporary file first and moved into place, so an interrupted run never leaves half a file)."""
    text = json.dumps(report, indent=2)
    print(text)
    if out:
        path = Path(out)
        path.parent.mkdir(parents=True, exist_ok=True)
        temporary = path.with_name(path.name + ".tmp")
        temporary.write_text(text + "\n")
        os.replace(temporary, path)


def add_task_arguments(parser: argparse.ArgumentParser, default_steps: int) -> None:
    """The arguments of a benchmark that measures each task in turn: ``--tasks`` (short names, default all),
    ``--steps`` (control steps per task) and ``--out`` (where to write the JSON)."""
    import vtwam_gym

    parser.add_argument("--tasks", nargs="*", default=list(vtwam_gym.TASK_NAMES))
    parser.add_argument("--steps", type=int, default=default_steps)
    parser.add_argument("--out", default=None, help="also write the JSON here")


def report_header(benchmark: str) -> dict:
    """The fields every report opens with: which benchmark, the command that ran it, and the machine (the load
    average before it ran: this machine is shared)."""
    return {
        "benchmark": benchmark,
        "command": " ".join(["python"] + sys.argv),
        "platform": platform.platform(),
        "cores": os.cpu_count(),
        "load_average_1min_before": os.getloadavg()[0],
    }


def cpu_time_counters() -> list[int] | None:
    """The machine's cumulative CPU time counters (the ``cpu`` line of ``/proc/stat``: user, nice, system, idle,
    iowait, irq, softirq, steal, ... in clock ticks), or None where there is no ``/proc/stat``."""
    try:
        with open("/proc/stat") as stat:
            fields = stat.readline().split()
    except OSError:
        return None
    return [int(value) for value in fields[1:]] if fields and fields[0] == "cpu" else None


def steal_fraction(before: list[int] | None, after: list[int] | None) -> float | None:
    """The share of CPU time the hypervisor gave to other guests (``steal``) between two
    :func:`cpu_time_counters` readings, over all cores; None where either is missing.  A shared virtual machine
    that runs slowly for minutes at a time shows it here."""
    if before is None or after is None or len(before) < 8 or len(after) < 8:
        return None
    total = sum(after[:8]) - sum(before[:8])
    return (after[7] - before[7]) / total if total > 0 else None

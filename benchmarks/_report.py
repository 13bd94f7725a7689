"""What every benchmark does with its JSON report: print it, and write it atomically where asked."""

from __future__ import annotations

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

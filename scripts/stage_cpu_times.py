"""``python -m torchmap.fit`` with report.json "timings" in CPU seconds of the process, not wall.

On a machine shared with other jobs a stage's wall time says more about the other jobs than
about the stage. This runs the same command (every argument goes to ``torchmap.fit``) with the
pipeline's stage clock reading ``time.process_time`` instead of ``time.perf_counter``, and
prints one JSON line to stderr: the imports' CPU time, the process's user and system time, and
every stage's CPU time (docs/speed.md, "The default run"). The outputs are the command's own
up to round-off: the timings in report.json mean CPU seconds, and the process's other heap
layout can move the follower fit's last bits and with them every metric a little (docs/speed.md).

Usage:
    python scripts/stage_cpu_times.py --out runs/cpu --quiet
"""

from __future__ import annotations

import json
import resource
import sys
import time
import types
from pathlib import Path

_START = time.process_time()

import torchmap.cli.fit as fit_cli  # noqa: E402
import torchmap.pipeline.run as pipeline_run  # noqa: E402

_IMPORTS = time.process_time() - _START


def main(argv: list[str]) -> int:
    if "--out" not in argv:
        print("stage_cpu_times.py: give --out DIR (the run's outputs and report.json)", file=sys.stderr)
        return 2
    pipeline_run.time = types.SimpleNamespace(perf_counter=time.process_time)  # the stage clock only
    rc = fit_cli.main(argv)
    if rc:
        return rc
    usage = resource.getrusage(resource.RUSAGE_SELF)
    timings = json.loads((Path(argv[argv.index("--out") + 1]) / "report.json").read_text())["timings"]
    print(json.dumps({"imports": round(_IMPORTS, 2), "user": round(usage.ru_utime, 2), "system": round(usage.ru_stime, 2),
                      **{k: round(v, 2) for k, v in timings.items()}}), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

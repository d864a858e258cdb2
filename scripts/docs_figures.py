"""The figures under docs/figures/, remade from runs of the code as it is.

    python scripts/docs_figures.py [--runs runs/docs] [--data DIR ...] [--benchmark DIR]

Runs, each with ``python -m torchmap.fit`` into ``<runs>/<name>`` (a run folder that already
holds a report.json is reused: delete it to remake it):

- ``paper``: the default run (the paper's experiment, simulated), giving ``fig10``, ``fig11``,
  ``fig14_20``, ``fig15_21``, ``fig24`` and ``fig26``;
- ``carmen_fhw``: ``configs/carmen.toml`` on the shipped fhw log, giving ``carmen_fhw_classes``
  and ``carmen_fhw_occupancy``;
- ``carmen_aces``: the same on the aces log where a ``--data`` folder holds it (the repository
  does not ship it), giving ``carmen_aces_occupancy``.

``carmen_fhw_models.png`` is ``scripts/carmen_benchmark.py``'s ``maps_fhw.png``, copied when
``--benchmark`` names that script's output folder. A figure whose run cannot be made here is
left as it is and listed at the end, with the exit status 1.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs" / "figures"

PAPER = {f"{name}.png": f"{name}.png" for name in (
    "fig10_pose_prediction", "fig11_pose_correction", "fig14_20_a11_observed", "fig15_21_a22_observed",
    "fig24_classes", "fig26_expected_duration_log")}


def _run(out: Path, args: list[str]) -> bool:
    """``python -m torchmap.fit`` into ``out`` unless it already holds a finished run."""
    if (out / "report.json").is_file():
        print(f"docs_figures: reusing {out}", flush=True)
        return True
    cmd = [sys.executable, "-m", "torchmap.fit", "--out", str(out), "--quiet", *args]
    print("docs_figures: " + " ".join(cmd), flush=True)
    return subprocess.run(cmd, cwd=ROOT).returncode == 0


def _copy(src_dir: Path, names: dict[str, str], missing: list[str]) -> None:
    for src, dst in names.items():
        path = src_dir / src
        if path.is_file():
            shutil.copyfile(path, DOCS / dst)
            print(f"docs_figures: docs/figures/{dst} <- {path}")
        else:
            missing.append(f"docs/figures/{dst}: {path} was not written")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=Path, default=ROOT / "runs" / "docs", help="folder of the runs")
    p.add_argument("--data", nargs="*", type=Path, default=[ROOT / "data" / "carmen"], metavar="DIR",
                   help="folders holding NAME-corrected.log.gz CARMEN logs")
    p.add_argument("--benchmark", type=Path, default=None, help="an output folder of scripts/carmen_benchmark.py")
    args = p.parse_args(argv)
    DOCS.mkdir(parents=True, exist_ok=True)
    missing: list[str] = []

    if _run(args.runs / "paper", []):
        _copy(args.runs / "paper" / "figures", PAPER, missing)
    else:
        missing.append("the paper figures: the default run failed")

    carmen_config = str(ROOT / "configs" / "carmen.toml")
    for log, names in (("fhw", {"fig24_classes.png": "carmen_fhw_classes.png",
                                "stationary_occupancy.png": "carmen_fhw_occupancy.png"}),
                       ("aces", {"stationary_occupancy.png": "carmen_aces_occupancy.png"})):
        found = [d / f"{log}-corrected.log.gz" for d in args.data if (d / f"{log}-corrected.log.gz").is_file()]
        if not found:
            missing.append(f"{', '.join(names.values())}: no {log}-corrected.log.gz in {', '.join(map(str, args.data))}")
            continue
        out = args.runs / f"carmen_{log}"
        if _run(out, ["--config", carmen_config, "--set", f'input.path="{found[0]}"']):
            _copy(out / "figures", names, missing)
        else:
            missing.append(f"{', '.join(names.values())}: the run on {found[0]} failed")

    if args.benchmark is not None:
        _copy(args.benchmark, {"maps_fhw.png": "carmen_fhw_models.png"}, missing)
    else:
        missing.append("docs/figures/carmen_fhw_models.png: give --benchmark DIR (scripts/carmen_benchmark.py --out DIR)")

    if missing:
        print("docs_figures: not remade, left as they were:\n" + "".join(f"  {m}\n" for m in missing), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

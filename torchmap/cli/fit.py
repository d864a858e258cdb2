"""``python -m torchmap.fit``: the command line that maps any source end to end.

This module only wires: it parses the arguments, resolves and checks the config, and calls
:func:`torchmap.pipeline.run.run`, which loads the source (``torchmap.sources.SOURCES[input.source]``:
the simulator, a telemetry recording, a CARMEN log or a ROS bag) and fits, evaluates and writes
the outputs (map.npz, report.json/.md, figures/*.png, config.toml, checkpoints) the same way
for every source.

Everything about the config (unknown keys, wrong types, bad values, missing files, a bag
without its topics) is checked before any work; the exit status is 2 and the message names the
key. ``--resume`` reuses the checkpoints in ``OUT/checkpoint/`` (the per-step evidence, the
alignment rounds, the fit state); a checkpoint written under a different config is refused,
not mixed in. ``--resume`` with no checkpoint (a missing or empty ``OUT/checkpoint/``) says so
on one line and starts from scratch.

A recording or log that cannot give a map (empty, not telemetry, fewer than two loops) and an
output folder that cannot be written are errors too (exit status 2, one line), and the run
then removes what it created (never what the folder held before). Ctrl-C stops a run with one
line that names the command that resumes it (exit status 130); every output file is written
atomically with the mode the umask gives (torchmap.io).

Example::

    python -m torchmap.fit --out runs/paper
    python -m torchmap.fit --config torchmap/configs/small.toml --set run.loops=5 --solver paper
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import sys
from pathlib import Path

import torch

from torchmap import sources
from torchmap.config import Config, ConfigError, load_config
from torchmap.io import atomic_write_bytes
from torchmap.pipeline.interrupt import sigint_guard
from torchmap.pipeline.components import fit_components
from torchmap.pipeline.report import class_scores_line
from torchmap.pipeline.run import run
from torchmap.sources import InputError

__all__ = ["main"]


# --------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m torchmap.fit",
        description="Fit an HMM dynamic map with a GRF prior to the paper's experiment (or a recording).",
    )
    p.add_argument("--config", metavar="FILE", default=None, help="TOML run config (default: the packaged paper.toml)")
    p.add_argument("--out", metavar="DIR", default=None, help="output directory (overrides run.out)")
    p.add_argument("--set", metavar="SECTION.KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override one config value (TOML literal; repeatable)")
    p.add_argument("--solver", default=None, help='fit.solver: "em", "map", "paper" or "independent"')
    p.add_argument("--device", default=None, help='run.device: "cpu" or "cuda"')
    p.add_argument("--resume", action="store_true",
                   help="continue from OUT/checkpoint/ (same --out and config); without a checkpoint there, "
                        "say so and start from scratch")
    p.add_argument("--telemetry", metavar="FILE", default=None,
                   help="read a telemetry recording instead of simulating (input.source = telemetry)")
    p.add_argument("--quiet", action="store_true", help="no progress bars (run.progress = false)")
    return p


def _resolve_config(args: argparse.Namespace) -> Config:
    overrides = list(args.overrides)
    # Dedicated flags are shorthands for --set and go last, so they win.
    if args.solver is not None:
        overrides.append(f"fit.solver={json.dumps(args.solver)}")
    if args.device is not None:
        overrides.append(f"run.device={json.dumps(args.device)}")
    if args.out is not None:
        overrides.append(f"run.out={json.dumps(str(args.out))}")
    if args.telemetry is not None:
        overrides += ["input.source=\"telemetry\"", f"input.path={json.dumps(str(args.telemetry))}"]
    if args.quiet:
        overrides.append("run.progress=false")
    if args.config is not None and Path(args.config).is_dir():
        raise ConfigError(f"--config: {str(args.config)!r} is a directory, not a TOML file")
    try:
        cfg = load_config(args.config, overrides)
    except (OSError, UnicodeDecodeError) as err:  # unreadable, or not text
        raise ConfigError(f"--config: cannot read {str(args.config)!r}: {getattr(err, 'strerror', None) or err}") from None
    _check_runnable(cfg)
    _check_out(cfg.run.out)
    return cfg


def _check_out(out: str) -> None:
    """run.out must be a folder or creatable as one: no existing file on its path."""
    p = Path(out)
    for q in (p, *p.parents):
        if q.exists():
            if not q.is_dir():
                what = "is a file" if q == p else f"lies under {str(q)!r}, which is a file"
                raise ConfigError(f"run.out: {out!r} {what}, not a directory")
            return


def _check_runnable(cfg: Config) -> None:
    """Checks that need the file system or this CLI's scope; still before any work."""
    sources.check(cfg)  # input.source, its keys, and the input exists and opens (the source's own checks)
    if cfg.run.device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"run.device: {cfg.run.device!r} requested but CUDA is not available")
    fit_components(cfg)  # the fit's emission, prior and solver (e.g. the "paper" solver takes only the dense prior)
    pp = cfg.pose.pose_points
    if not (pp in ("merwe1", "mean") or (pp.isdigit() and int(pp) >= 1)):
        raise ConfigError(f'pose.pose_points must be "merwe1", "mean" or a positive sample count such as "16", got {pp!r}')


class _OutputGuard:
    """What the output folder held before a run, so that a run that fails on its input removes
    exactly what it created: the folder if the run made it, else its new config.toml (an old
    one gets its content back) and a checkpoint folder the run made; nothing else is touched."""

    def __init__(self, out: str) -> None:
        self.out = Path(out)
        self.root = None  # the topmost folder on the path that does not exist yet
        for q in (self.out.absolute(), *self.out.absolute().parents):
            if os.path.lexists(q):
                break
            self.root = q
        self.had_ckpt = (self.out / "checkpoint").exists()
        cfg_path = self.out / "config.toml"
        self.config = cfg_path.read_bytes() if self.root is None and cfg_path.is_file() else None

    def undo(self) -> None:
        if self.root is not None:
            shutil.rmtree(self.root, ignore_errors=True)
            return
        cfg_path = self.out / "config.toml"
        if self.config is not None:
            atomic_write_bytes(cfg_path, self.config)
        elif cfg_path.is_file():
            cfg_path.unlink()
        if not self.had_ckpt:
            shutil.rmtree(self.out / "checkpoint", ignore_errors=True)


def _resume_notice(out: str) -> None:
    """--resume on a folder without a checkpoint: one line, and the run starts from scratch."""
    ckpt = Path(out) / "checkpoint"
    why = "does not exist" if not ckpt.is_dir() else "is empty" if not any(ckpt.iterdir()) else None
    if why:
        print(f"torchmap.fit: --resume: {str(ckpt)!r} {why}; starting from scratch", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m torchmap.fit`` and ``torchmap-fit``; returns the exit status
    (0; 2 on a bad config, input or output folder, with one line and nothing left half-written;
    130 on Ctrl-C, with the command that resumes)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = _parser().parse_args(argv)
    try:
        cfg = _resolve_config(args)
    except ConfigError as err:
        print(f"torchmap.fit: config error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("torchmap.fit: interrupted before any work", file=sys.stderr)
        return 130
    if args.resume:
        _resume_notice(cfg.run.out)
    guard = _OutputGuard(cfg.run.out)
    try:
        with sigint_guard():
            report = run(cfg, resume=args.resume)
    except (ConfigError, InputError) as err:
        guard.undo()
        kind = "config error" if isinstance(err, ConfigError) else "input error"
        print(f"torchmap.fit: {kind}: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        again = argv if args.resume else [*argv, "--resume"]
        print(f"torchmap.fit: interrupted; checkpoints are in {str(Path(cfg.run.out) / 'checkpoint')!r}; continue "
              f"with the same --out and config: {shlex.join(['python', '-m', 'torchmap.fit', *again])}", file=sys.stderr)
        return 130
    print(_summary(report, cfg.run.out))
    return 0


def _summary(report: dict, out: str) -> str:
    """The lines a finished run prints on stdout: the output folder and the accuracy first, and
    last what a dynamic map promises, precision / recall per class (the identifiable cells where
    the run has them, else the observed ones); a run scored on held-out steps ends with those scores."""
    if report.get("heldout"):
        h = report["heldout"]
        return (f"outputs in {out}\nheld-out log-loss: " + ", ".join(f"{m} {v['logloss']:.4f}" for m, v in h.items()))
    block = report.get("observed")
    if not block:
        return f"outputs in {out}"
    lines = [f"outputs in {out}",
             f"observed accuracy {100 * block['accuracy']:.1f} % over {block['cells']} cells; "
             f"all cells {100 * report['all']['accuracy']:.1f} %"]
    ident = report.get("identifiable")
    name, per_class = ("identifiable", ident) if ident and ident.get("precision") else ("observed", block)
    if per_class.get("precision"):
        lines.append(class_scores_line(per_class, name))
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())

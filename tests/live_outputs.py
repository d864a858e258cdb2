"""What the live command wrote after each step, for the live tests (tests/test_live.py, tests/test_live_robot.py)."""

from __future__ import annotations

import numpy as np

import torchmap.cli.live as live
from torchmap.model.dynmap import DynamicMap


def record_written_maps(monkeypatch) -> list:
    """Spy on the live command's per-step writes: returns a list that gets, after every write of
    ``map.npz``, ``(steps, the DynamicMap it holds, all its arrays)``."""
    seen = []
    write = live._write_outputs

    def spy(out_dir, mapper, forecasts, unit, *, steps, t_end):
        write(out_dir, mapper, forecasts, unit, steps=steps, t_end=t_end)
        with np.load(out_dir / "map.npz", allow_pickle=False) as z:
            seen.append((steps, DynamicMap.load(out_dir / "map.npz"), {k: z[k] for k in z.files}))

    monkeypatch.setattr(live, "_write_outputs", spy)
    return seen

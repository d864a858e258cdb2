"""The pipeline: one path from any source's ``SourceRun`` to the outputs.

Takes a resolved config; gives the run folder: ``map.npz``, ``report.json`` / ``report.md``,
``figures/*.png``, the resolved ``config.toml``, checkpoints for ``--resume``, and ROS
``map_server`` files on request.

- :mod:`.run`: ``run(cfg)`` (``torchmap.pipeline.run.run``), ``run_source``, ``start_run``
- :mod:`.report`, :mod:`.figures`, :mod:`.export`: the outputs; :mod:`.interrupt`: Ctrl-C
- :mod:`.foxglove`: map layers to a Foxglove WebSocket server and MCAP files (the ``foxglove`` extra)
"""

from __future__ import annotations

from torchmap._lazy import lazy_exports

# public name -> module that defines it (imported on first use)
_EXPORTS = {
    "run_source": "torchmap.pipeline.run",
    "start_run": "torchmap.pipeline.run",
    "fit_with_checkpoints": "torchmap.pipeline.run",
    "write_report": "torchmap.pipeline.report",
    "render_all": "torchmap.pipeline.figures",
    "export_ros": "torchmap.pipeline.export",
    "sigint_guard": "torchmap.pipeline.interrupt",
    "FoxglovePublisher": "torchmap.pipeline.foxglove",
}

__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)

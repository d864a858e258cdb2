"""The run's report: ``report.json`` for programs and ``report.md`` for people.

Both hold the same content: Table 3 confusion blocks (observed, unobserved, all cells) beside
the paper's own Table 3 and its 96 % accuracy on observed space, per-class recall and the full
confusion matrix, Table 1 (the four free points), iteration counts, the convergence history,
stage timings and the resolved config; a run scored on held-out steps (a lidar log) ends with
the held-out table. Both files are written atomically. A run without truth (a recording, a
lidar log) has no Table 3 or recall, and report.md leaves those sections out, as it does an
empty Table 1 there.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from torchmap.evaluation.metrics import PAPER_ACCURACY_OBSERVED, PAPER_TABLE1, PAPER_TABLE3, TABLE3_KEYS, TRUTH_CLASSES
from torchmap.io import atomic_write_json, atomic_write_text

__all__ = ["write_report", "render_markdown", "class_scores_line"]

_BLOCKS = ("observed", "unobserved", "all", "identifiable", "identifiable_unmixed")  # the last two are optional


def _fmt(x: Any, digits: int = 3) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.{digits}f}"
    return str(x)


def class_scores_line(block: dict, name: str) -> str:
    """``"<name> cells, precision / recall: free P / R, occupied ..., low dyn. ..., high dyn. ...;
    called dynamic D %"``: a confusion block's (torchmap.evaluation.metrics.confusion) console line."""
    labels = (("free", "free"), ("occupied", "occupied"), ("low_dynamic", "low dyn."), ("high_dynamic", "high dyn."))
    line = f"{name} cells, precision / recall: " + ", ".join(
        f"{label} {_fmt(block['precision'].get(c))} / {_fmt(block['recall'].get(c))}" for c, label in labels)
    if block.get("dynamic_share") is not None:
        line += f"; called dynamic {100 * block['dynamic_share']:.1f} %"
    return line


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f} %"


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join(" --- " for _ in header) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def _unit(report: dict) -> str:
    """The run's length unit (``input.unit`` of the resolved config: cm for the paper's experiment, m for lidar)."""
    return ((report.get("config") or {}).get("input") or {}).get("unit") or "unit"


def _grid_lines(grid: dict | None, unit: str) -> list[str]:
    """One line on the map's grid and the unit every length of the report is in."""
    if not grid:
        return [f"Lengths in {unit} (input.unit).", ""]
    (x0, y0), r, (H, W) = grid["origin"], grid["resolution"], grid["shape"]
    return [f"Grid: {H} x {W} cells of {r:g} {unit}, lower-left corner at ({x0:g}, {y0:g}) {unit}; "
            f"lengths in {unit} (input.unit).", ""]


def _pose_consistency_lines(pc: dict | None, unit: str = "unit") -> list[str]:
    """The "Pose consistency" section from ``extra.pose_consistency`` (torchmap.poses.consistency);
    ``unit``: the run's length unit."""
    if not pc:
        return []
    lines = ["## Pose consistency", "",
             f"Mark model `{pc.get('mark_model', '?')}`. An honest covariance has mean NEES 3 (2 for the position), "
             "95 % / 99 % of the true poses inside the 95 % / 99 % ellipses, and mean loop-closure NIS 3.", ""]
    pooled = pc.get("pooled")
    if pooled:
        per = pc.get("per_loop", {})
        mean3 = per.get("mean_nees3") or []
        rows = [["steps (all loops)", str(pooled["n"])],
                ["mean NEES, pose (3-D)", _fmt(pooled["mean_nees3"])],
                ["mean NEES, position (2-D)", _fmt(pooled["mean_nees2"])],
                ["inside the 95 % ellipse, position / pose", f"{_pct(pooled['coverage95_2d'])} / {_pct(pooled['coverage95_3d'])}"],
                ["inside the 99 % ellipse, position / pose", f"{_pct(pooled['coverage99_2d'])} / {_pct(pooled['coverage99_3d'])}"],
                [f"median position error [{unit}]", _fmt(pooled["median_position_error"])]]
        if mean3:
            rows.append(["per-loop mean NEES (3-D): min / median / max",
                         f"{_fmt(min(mean3))} / {_fmt(sorted(mean3)[len(mean3) // 2])} / {_fmt(max(mean3))}"])
        lines += _table(["quantity", "value"], rows) + [""]
    closure = pc.get("closure")
    if closure:
        rows = [["loops", str(closure["loops"])], ["mean NIS (3 when consistent)", _fmt(closure["mean_nis"])],
                ["fraction above the chi2(3) 95 % quantile", _pct(closure["fraction_above_chi2_95"])]]
        xyphi = f"(x, y [{unit}], phi [rad])"
        for key, label in (("innovation_mean", f"innovation mean {xyphi}"), ("innovation_sd", f"innovation sd {xyphi}"),
                           ("innovation_sd_predicted", f"predicted innovation sd {xyphi}")):
            if key in closure:
                rows.append([label, ", ".join(f"{v:.4g}" for v in closure[key])])
        lines += ["Loop closure (no truth needed):", ""] + _table(["quantity", "value"], rows) + [""]
    lines += _mark_lines(pc.get("follower"), pc.get("mark_check"), unit)
    return lines


def _mark_lines(follower: dict | None, check: dict | None, unit: str = "unit") -> list[str]:
    """The follower's state at the mark (torchmap.poses.follower) and the mark check beside the NIS;
    ``unit``: the run's length unit."""
    if not follower:
        return []
    rows = [["pose.mark_spread", str(follower.get("mark_spread", "?"))]]
    if "error" in follower or "note" in follower:
        rows.append(["follower fit", follower.get("error") or follower.get("note")])
    est, pop = follower.get("estimate"), follower.get("population")
    used = (", with the offset, used by the mark model" if follower.get("mark_spread") == "estimate" else
            ", not used: the mark model has pose.mark_cross_sd / pose.mark_heading_sd")
    if est and pop:
        fit = follower.get("fit", {})
        rows += [[f"follower gains (cross-track, heading) [rad/s per {unit}, 1/s]", ", ".join(f"{v:.4g}" for v in fit.get("gains", []))],
                 [f"window before the mark [{unit}] / steps", f"{_fmt(follower.get('window'))} / {fit.get('steps', '-')}"],
                 [f"offset at the mark (cross-track [{unit}], heading [rad]) +- sd",
                  ", ".join(f"{m:.4g} +- {s:.2g}" for m, s in zip(pop["mean"], pop["offset_sd"]))],
                 [f"spread estimated (cross_sd [{unit}], heading_sd [rad], correlation){used}",
                  f"{est['cross_sd']:.4g}, {est['heading_sd']:.4g}, {est['correlation']:.2f}"],
                 ["identified by the commands (cross-track, heading)", ", ".join(str(v) for v in pop["identified"])]]
    if check and "mean_nees" in check:
        k = check["expected_mean_nees"]
        rows += [[f"mark check: mean NEES at the mark, commands for truth ({k:.0f} when honest, over "
                  f"{'cross-track and heading' if k == 2 else 'the identified component'})",
                  f"{_fmt(check['mean_nees'])} +- {_fmt(check['mean_nees_se'])} (low bound {_fmt(check['mean_nees_low'])})"],
                 ["mark check: spread seen / spread modelled (cross-track, heading; 1 when honest)",
                  ", ".join(f"{v:.3g}" for v in check["ratio"])],
                 [f"mark check: healthy (low bound <= {k:.0f}; above: the mark model is overconfident)",
                  str(check["healthy"])]]
    elif check and "error" in check:
        rows.append(["mark check", check["error"]])
    elif check:
        rows.append(["mark check", "no component identified by the commands: nothing to check"])
    return ["Mark model, from the follower's commands before each detection (no truth needed; a loop's "
            "dead reckoning hides the mark from the NIS above):", ""] + _table(["quantity", "value"], rows) + [""]


def _evidence_lines(ev: dict | None) -> list[str]:
    """The "evidence" block: how each true class's steps read, while present and while absent."""
    if not ev:
        return []
    lines = ["## Evidence per true class (identifiable cells)", "",
             "Share of (cell, step) pairs whose own evidence reads occupied / free / nothing under the fitted "
             "emission, and with at least one hit, while the cell is truly occupied (present) and free (absent).", ""]
    rows = []
    false_dynamic = ev.get("false_dynamic")
    for cls, block in ev.items():
        if cls == "false_dynamic":
            continue
        for state, e in block.items():
            rows.append([cls, state, str(e["pairs"]), _pct(e["occupied"]), _pct(e["free"]), _pct(e["unseen"]),
                         _pct(e["any_hit"]) if "any_hit" in e else "n/a"])
    lines += _table(["class", "state", "pairs", "reads occupied", "reads free", "unseen", "any hit"], rows) + [""]
    if false_dynamic:
        bins = list(next(iter(false_dynamic.values()))["distance"])
        lines += ["False dynamic calls (static cells called low or high dynamic) by their distance to the nearest "
                  "true face [cells]:", ""]
        rows = [[cls, str(b["cells"]), *[str(b["distance"][k]) for k in bins]] for cls, b in false_dynamic.items()]
        lines += _table(["truth", "called dynamic", *bins], rows) + [""]
    return lines


def _lidar_input_lines(block: dict | None) -> list[str]:
    """The "Lidar input" section from report.json "lidar_input" (torchmap.sources.lidar.input_summary)."""
    if not block:
        return []
    lines = ["## Lidar input", ""]
    for note in block.get("notes") or []:
        lines += [note, ""]
    return lines + _table(["quantity", "value"], block.get("table") or []) + [""]


def _input_warning_lines(warnings: list[str] | None) -> list[str]:
    """The "Input warnings" section from report.json "input_warnings": one line per input file
    that was cut short or partly unreadable (what was wrong, how much was skipped)."""
    if not warnings:
        return []
    return ["## Input warnings", "", "The input was not read whole; the map is fitted to what could be read.", "",
            *[f"- **Warning:** {w}" for w in warnings], ""]


def _classification_lines(report: dict, blocks: list[str]) -> list[str]:
    """Table 3 (each evaluated block beside the paper's row) and the recall per true class."""
    lines = ["## Classification (the paper's Table 3)", ""]
    lines += [
        "Letter pair = predicted class; T when the truth is the same class, F when not; UN = predicted unknown. "
        "Accuracy = (TF + TO + TLD + THD) / cells. The paper's row is its whole experiment grid. "
        "'identifiable' (simulated runs) = the observed cells whose class the data can reveal at all: "
        "free cells, and object cells observed at least once while their object was there; "
        "'identifiable_unmixed' = those no object face crosses (a cell a face crosses is labelled by its "
        "centre, but reflects beams whichever side of the face the centre lies).",
        "",
    ]
    header = ["block", *TABLE3_KEYS, "cells", "accuracy"]
    rows = []
    for block in blocks:
        b = report[block]
        rows.append([block, *[str(b[k]) for k in TABLE3_KEYS], str(b["cells"]), _pct(b["accuracy"])])
    paper_cells = sum(PAPER_TABLE3.values())
    rows.append(
        ["paper (Table 3)", *[str(PAPER_TABLE3[k]) for k in TABLE3_KEYS], str(paper_cells),
         f"{_pct(PAPER_ACCURACY_OBSERVED)} (observed)"]
    )
    lines += _table(header, rows) + [""]

    lines += ["## Precision, recall and F1 per class", "",
              "Per class: precision (of the cells given the class, the share truly of it) / recall (of the cells "
              "truly of it, the share given it) / F1. 'called dynamic' = the share of the block's cells called low "
              "or high dynamic (on a static world, all of them false).", ""]
    rows = []
    for block in blocks:
        b = report[block]
        prec, f1 = b.get("precision") or {}, b.get("f1") or {}
        rows.append([block, *[f"{_pct(prec.get(c))} / {_pct(b['recall'][c])} / {_pct(f1.get(c))}" for c in TRUTH_CLASSES],
                     _pct(b.get("dynamic_share"))])
    return lines + _table(["block", *TRUTH_CLASSES, "called dynamic"], rows) + [""]


def _heldout_markdown(heldout: dict, protocol: dict) -> str:
    """The held-out section that ends report.md of a run scored on held-out steps (a lidar log)."""
    lines = [
        "",
        "## Held-out prediction",
        "",
        f"Fitted on windows 0..{protocol['n_train'] - 1} of {protocol['n_windows']}; every later window t is "
        f"predicted from windows < t ({protocol['predictor']} predictor) and scored on its cells with "
        f"|L_t| > {protocol['threshold']:g}; predictions clipped to [{protocol['eps']:g}, 1 - {protocol['eps']:g}].",
        "",
        "| model | AUC | log-loss [nats] | Brier | n |",
        "| --- | --- | --- | --- | --- |",
    ]
    for name, h in heldout.items():
        lines.append(f"| {name} | {h['auc']:.4f} | {h['logloss']:.4f} | {h['brier']:.4f} | {h['n']} |")
    return "\n".join(lines) + "\n"


def render_markdown(report: dict) -> str:
    """``report.md`` text from the report dict that :func:`write_report` writes as JSON."""
    cfg = report.get("config", {})
    name = cfg.get("run", {}).get("name", "run")
    solver = cfg.get("fit", {}).get("solver", "?")
    lines = [f"# torchmap report: {name}", ""]
    unit = _unit(report)
    lines += [f"Solver `{solver}`; {report.get('iterations', {}).get('total', '?')} iterations.", ""]
    lines += _grid_lines((report.get("extra") or {}).get("grid"), unit)
    lines += _input_warning_lines(report.get("input_warnings"))
    lines += _lidar_input_lines(report.get("lidar_input"))

    # Tables 3 and the recall need the truth (simulated runs): a recording or a lidar log has
    # none, and its report leaves them out rather than print the paper's row alone.
    evaluated = [block for block in _BLOCKS if report.get(block)]
    if evaluated:
        lines += _classification_lines(report, evaluated)
    lines += _evidence_lines(report.get("evidence"))

    if report.get("all"):
        lines += ["## Confusion matrix, all cells (rows: truth, columns: predicted)", ""]
        m = report["all"]["matrix"]
        pred_names = report["all"]["labels"]["pred"]
        lines += _table(["truth \\ pred", *pred_names], [[t, *map(str, m[k])] for k, t in enumerate(TRUTH_CLASSES)])
        lines += [""]

    table1 = report.get("table1") or []
    if table1 or evaluated:  # "none found" is worth saying only where the paper's experiment ran
        lines += ["## Table 1: selected free points", ""]
    if table1:
        header = ["free point", *[str(p["point"]) for p in table1]]
        rows = [
            ["cell (row, col)", *[f"({p['ij'][0]}, {p['ij'][1]})" for p in table1]],
            ["free observations", *[str(p["free"]) for p in table1]],
            ["occupied observations", *[str(p["occupied"]) for p in table1]],
            ["paper's free observations", *[str(t) for t in PAPER_TABLE1[: len(table1)]]],
        ]
        for key in ("a11", "a22", "iterations"):
            if all(key in p for p in table1):
                rows.append([key, *[_fmt(p[key], 4) for p in table1]])
        lines += _table(header, rows) + [""]
    elif evaluated:
        lines += ["No cell with free and without occupied observations.", ""]

    lines += ["## Iterations", ""]
    lines += _table(["quantity", "value"], [[k, _fmt(v, 4)] for k, v in (report.get("iterations") or {}).items()])
    lines += [""]
    history = report.get("history") or {}
    values = history.get("values") or history.get("history") or []
    if values:
        lines += [
            f"Convergence ({history.get('name', 'objective')}): first {_fmt(float(values[0]), 6)}, "
            f"last {_fmt(float(values[-1]), 6)}, {len(values)} values.",
            "",
        ]

    lines += ["## Timings [s]", ""]
    timings = report.get("timings") or {}
    lines += _table(["stage", "seconds"], [[k, f"{v:.3f}"] for k, v in timings.items()]) + [""]

    for key, title in (("telemetry_counts", "Telemetry"), ("loop_report", "Loops")):
        if report.get(key):
            lines += [f"## {title}", ""]
            lines += _table(["quantity", "value"], [[k, _fmt(v)] for k, v in report[key].items() if not isinstance(v, (list, dict))])
            lines += [""]
    lines += _pose_consistency_lines((report.get("extra") or {}).get("pose_consistency"), unit)
    if report.get("extra"):
        lines += ["## Other", ""]
        lines += _table(["quantity", "value"], [[k, _fmt(v)] for k, v in report["extra"].items() if not isinstance(v, (list, dict))])
        lines += [""]
    lines += ["The resolved config is in `config.toml` and under `config` in `report.json`.", ""]
    text = "\n".join(lines)
    protocol = (report.get("extra") or {}).get("heldout_protocol")
    if report.get("heldout") and protocol:
        text += _heldout_markdown(report["heldout"], protocol)
    return text


def write_report(
    out_dir: str | os.PathLike,
    *,
    evaluation: dict,
    timings: dict,
    config_dict: dict,
    table1: list,
    iterations: dict,
    history: dict,
    telemetry_counts: dict | None = None,
    loop_report: dict | None = None,
    extra: dict | None = None,
    evidence: dict | None = None,
    entries: dict | None = None,
) -> tuple[Path, Path]:
    """Write ``report.json`` and ``report.md`` into ``out_dir`` (atomically).

    ``evidence`` (simulated runs): :func:`torchmap.evaluation.metrics.evidence_block`'s per-class shares,
    written as the report's "evidence" entry.

    Args:
        out_dir: output directory (created if missing)
        evaluation: :func:`torchmap.evaluation.metrics.evaluate_map`'s {"observed", "unobserved", "all"};
            without truth (a real recording) pass {} and the tables are left out
        timings: stage name -> seconds
        config_dict: the resolved config (:func:`torchmap.config.config_to_dict`)
        table1: :func:`torchmap.evaluation.metrics.table1_free_points` entries, optionally with
            ``a11``, ``a22``, ``iterations`` of their per-cell estimates
        iterations: iteration counts (e.g. {"total": 37, "e_steps": 37})
        history: convergence history (``ConvergenceMonitor.to_dict()`` or any JSON-able dict)
        telemetry_counts: parser counts by kind, when the input was telemetry
        loop_report: the loop splitter's report
        extra: anything else JSON-able worth keeping (e.g. invalid-reading counts)
        entries: further top-level entries, after ``loop_report``: a source's own (its reader's
            "telemetry_counts" / "carmen_counts", "loop_report", a lidar source's "lidar_input",
            rendered as report.md's "Lidar input" section), "input_warnings" (one line per input
            file cut short or partly unreadable: report.md's "Input warnings") and the held-out scores
            ("heldout", with ``extra["heldout_protocol"]``: report.md ends with their table)
    Returns:
        (path of report.json, path of report.md)
    Raises:
        ValueError: an evaluation block that lacks a Table 3 key, or whose counts do not add
            up to its number of cells.
    """
    for block, b in evaluation.items():
        missing = [k for k in (*TABLE3_KEYS, "cells", "accuracy", "recall") if k not in b]
        if missing:
            raise ValueError(f"evaluation[{block!r}] lacks {missing}; pass torchmap.evaluation.metrics.confusion() blocks")
        if sum(b[k] for k in TABLE3_KEYS) != b["cells"]:
            raise ValueError(f"evaluation[{block!r}]: Table 3 counts do not add up to cells = {b['cells']}")
    report = {
        **{block: evaluation.get(block) for block in _BLOCKS},
        "paper": {"table3": dict(PAPER_TABLE3), "accuracy_observed": PAPER_ACCURACY_OBSERVED, "table1": list(PAPER_TABLE1)},
        "timings": {k: float(v) for k, v in timings.items()},
        "config": config_dict,
        "table1": table1,
        "iterations": iterations,
        "history": history,
    }
    if telemetry_counts is not None:
        report["telemetry_counts"] = telemetry_counts
    if loop_report is not None:
        report["loop_report"] = loop_report
    report.update(entries or {})
    if extra is not None:
        report["extra"] = extra
    if evidence is not None:
        report["evidence"] = evidence
    out = Path(out_dir)
    json_path = atomic_write_json(out / "report.json", report)
    md_path = atomic_write_text(out / "report.md", render_markdown(report))
    return json_path, md_path

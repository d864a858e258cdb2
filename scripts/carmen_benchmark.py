"""Held-out benchmark over the CARMEN logs: the GRF-HMM against the maps users already run.

One command, one Markdown table over every log: AUC, log-loss and Brier score with paired
spatial-block bootstrap intervals per model, the fit time, the k-step forecast decay, and one
log's maps per model as figures::

    python scripts/carmen_benchmark.py [--out runs/carmen_benchmark] [--logs LOG ...] [--data DIR ...] [--figure-log fhw]

Which logs: ``--logs`` takes log names (aces, fhw, acapulco, edmonton, freiburg-101, csail,
belgioioso, orebro: the eight Radish logs, the default), files, or folders (every ``*.log`` /
``*.log.gz`` in them). A name is looked up as ``<name>-corrected.log.gz`` in the ``--data``
folders, the repository's ``data/carmen/`` by default, which holds fhw only; pass the folder that
holds the other logs with ``--data DIR``. Every log found is run; a requested log that is not
found is named at the end with the paths looked at, and the exit status is then 1.

Per log: read -> steps (120 s windows where the
timestamps are usable, else 40 scans per step; :func:`torchmap.readers.steps.step_indices`) ->
per-step evidence -> baselines and HMMs -> scores of the second half of the steps, each step
predicted from the steps before it only (:mod:`torchmap.evaluation.heldout`).

Every choice is made on a validation split inside the training steps: the models see steps
``0 .. n_fit - 1`` (n_fit = 60 % of the n_train training steps) and are scored on steps
``n_fit .. n_train - 1`` by the same protocol; the choice with the lowest validation log-loss
wins, then every model is refitted on the n_train training steps with its choice and scored
on steps ``n_train .. T - 1``, which no choice has seen. Choices: forgetting factor, IMAC's
Beta priors, FreMEn's order and floor, and for both HMMs the observation model ("paper"
log-odds or "learned" hit rates), the predictor ("hmm" or "bma"), and for the GRF-HMM the
prior means of a11 / a22. OctoMap keeps its published defaults.

One row scores the GRF-HMM online (``grf_online``, :func:`torchmap.evaluation.online.predict_online`):
an :class:`~torchmap.inference.online.OnlineMapper` is fed every step 0 .. T - 1 in order,
each step is predicted (``predict_next()``) before it is fed, and the parameters are refitted
warm as the steps arrive, so the test steps are predicted with parameters that have seen every
step before them, not only the training steps. It takes the batch GRF-HMM's validated emission
and prior means; its refit cadence (``refit_every``, ``refit_iter``) is chosen on the same
validation split (the mapper fed steps ``0 .. n_train - 1``, scored on ``n_fit .. n_train - 1``).
Its time is the whole online run over the T steps, refits included (the JSON adds every step's
time and the median step).

Writes ``<out>/benchmark.md`` (the table and notes), ``<out>/benchmark.json`` (everything) and
``<out>/maps_<log>.png`` (predicted occupancy of one evaluation step per model).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import torch

from torchmap.evaluation.baselines import octomap_states, predict_forgetting, predict_fremen, predict_from_states, predict_imac
from torchmap.config import SensorConfig
from torchmap.readers.carmen import read_carmen
from torchmap.readers.steps import step_indices
from torchmap.sensing.scan_evidence import build_window_grids, grid_for_scans, lidar_beam_model
from torchmap.model.evidence import Evidence
from torchmap.model.forecast import chain_forecast, persistence_forecasts
from torchmap.evaluation.heldout import ALL_MODELS
from torchmap.evaluation.scores import METRICS, score_predictions
from torchmap.evaluation.bootstrap import block_groups, bootstrap_scores, bootstrap_winner
from torchmap.evaluation.predictors import emission_log_odds, hmm_horizon_predictions, hmm_predictor_set, predict_static

DATA = Path(__file__).resolve().parents[1] / "data" / "carmen"  # the shipped log(s)
LOGS = ("aces", "fhw", "acapulco", "edmonton", "freiburg-101", "csail", "belgioioso", "orebro")
LABELS = {"static": "static grid", "octomap": "OctoMap (clamped)", "forgetting": "forgetting grid",
          "imac": "IMAC", "fremen": "FreMEn", "independent": "per-cell HMM", "grf": "GRF-HMM (torchmap)",
          "grf_online": "GRF-HMM online (torchmap)"}

# Candidate choices (validation split inside the training steps).
FORGET = (0.5, 0.7, 0.8, 0.9, 0.95)
IMAC_B = (2.0, 5.0, 10.0, 20.0, 50.0)
FREMEN = tuple((order, floor) for order in (0, 1, 2) for floor in (0.01, 0.05))
EMISSIONS = ("paper", "learned")
MEANS = ((0.5, 0.5), (0.9, 0.99))
PREDICTORS = ("hmm", "bma")
# The online GRF-HMM's (refit_every, refit_iter): a warm refit of at most refit_iter LBFGS
# iterations after every refit_every-th step. Short refits only: on fhw's validation split
# (8 steps) a cap of 40 took 2.3 times as long as 10 and scored worse (log-loss 0.295 vs 0.271).
ONLINE = ((1, 5), (1, 10), (2, 10))


# --------------------------------------------------------------------------------------
# Models: k-step predictions {k: (T, H, W)} of every step from the steps <= t - k
# --------------------------------------------------------------------------------------
def baseline_predictions(name: str, choice, L: torch.Tensor, states: torch.Tensor | None, n_fit: int,
                         K: int) -> dict[int, torch.Tensor]:
    if name == "static":
        return persistence_forecasts(predict_static(L), K)
    if name == "octomap":
        return persistence_forecasts(predict_from_states(states[: L.shape[0]]), K)
    if name == "forgetting":
        one = predict_forgetting(L, choice)
        # no new evidence for k - 1 steps: the old sum keeps fading, S -> lam^(k-1) S
        S = torch.logit(one.clamp(1e-300, 1 - 1e-16))
        out = {1: one}
        for k in range(2, K + 1):
            p = torch.full_like(one, 0.5)
            p[k - 1 :] = torch.sigmoid(S[: L.shape[0] - k + 1] * choice ** (k - 1))
            out[k] = p
        return out
    if name == "imac":
        b = choice
        p1, belief, lam_e, lam_x = predict_imac(L, prior_entry=(1.0, b), prior_exit=(1.0, b), return_filtered=True)
        out = {1: p1}
        for k in range(2, K + 1):
            p = torch.full_like(p1, 0.5)
            for t in range(k, L.shape[0]):
                s = t - k  # belief after step t - k, rates known then
                p[t] = chain_forecast(belief[s], 1.0 - lam_x[s], 1.0 - lam_e[s], k)
            out[k] = p
        return out
    if name == "fremen":
        order, floor = choice
        out = {}
        for k in range(1, K + 1):
            out[k], _ = predict_fremen(L, periods_from=n_fit, order=order, p_floor=floor, horizon=k)
        return out
    raise ValueError(name)


def fit_hmm(name: str, ev: Evidence, n_fit: int, grid, emission: str, means, args, max_iter: int | None = None,
            priors: dict | None = None):
    """One HMM fit on steps < n_fit. ``priors`` caches the GRF prior per kind across the fits of
    one log (same grid and kernel): the FFT prior then whitens its constant start only once."""
    from torchmap.inference.fit import fit_map
    from torchmap.evaluation.heldout import _default_grf_prior

    sub = ev.steps(slice(0, n_fit))
    kw = {"lengthscale": args.lengthscale, "variance": args.variance, "progress": False, "emission": emission}
    if name == "independent":
        kw.update(solver="independent")
    else:
        kw.update(solver="map", mean_a11=means[0], mean_a22=means[1], max_iter=max_iter or args.max_iter, tol=args.tol)
        prior = _default_grf_prior(sub.log_odds, grid, kw)
        if priors is not None and not isinstance(prior, str):
            prior = priors.setdefault(type(prior).__name__, prior)
        kw["prior"] = prior
    return fit_map(sub if emission != "paper" else sub.log_odds, grid, **kw)


def online_predictions(ev: Evidence, n_prior: int, grid, emission: str, means, cadence, args, K: int,
                       priors: dict | None = None) -> dict:
    """The GRF-HMM scored online (:func:`torchmap.evaluation.online.predict_online`) over every
    step of ``ev``: step t predicted by ``OnlineMapper.predict_next()`` before it is fed, the
    parameters refitted warm every ``cadence[0]`` steps (at most ``cadence[1]`` iterations).
    The same evidence, emission, prior means, kernel and prior kind (chosen, like the batch
    fits', from the steps ``< n_prior``) as :func:`fit_hmm`; "paper" is fed the log-odds only."""
    from torchmap.evaluation.heldout import _default_grf_prior
    from torchmap.evaluation.online import predict_online

    prior = _default_grf_prior(ev.log_odds[:n_prior], grid, {"lengthscale": args.lengthscale,
                                                              "variance": args.variance})
    if priors is not None and not isinstance(prior, str):
        prior = priors.setdefault(type(prior).__name__, prior)
    refit_every, refit_iter = cadence
    return predict_online(ev if emission != "paper" else ev.log_odds, grid=grid, horizons=K, emission=emission,
                          prior=prior, solver="map", refit_every=refit_every, refit_iter=refit_iter,
                          fit_options={"lengthscale": args.lengthscale, "variance": args.variance,
                                       "mean_a11": means[0], "mean_a22": means[1], "tol": args.tol})


def hmm_predictions(dm, ev: Evidence, predictor: str, K: int) -> dict[int, torch.Tensor]:
    L_f = emission_log_odds(ev, dm.meta.get("emission"))
    return hmm_horizon_predictions(L_f, dm, predictor, K)


def hmm_predictions_all(dm, ev: Evidence, K: int) -> dict[str, dict[int, torch.Tensor]]:
    """Every predictor's k-step predictions from one forward filter of the map."""
    L_f = emission_log_odds(ev, dm.meta.get("emission"))
    return hmm_predictor_set(L_f, dm, PREDICTORS, K)


# --------------------------------------------------------------------------------------
# One log
# --------------------------------------------------------------------------------------
def score_steps(p: torch.Tensor, L: torch.Tensor, steps: list[int], threshold: float, eps: float) -> dict:
    mask = L[steps].abs() > threshold
    return score_predictions(p[steps][mask], (L[steps] > 0)[mask], eps=eps)


def run_log(path: Path, args) -> dict:
    t_start = time.perf_counter()
    scans, counts = read_carmen(path)
    steps, info = step_indices(scans, step=args.step, window=args.window, scans_per_step=args.scans_per_step)
    if info["message"]:
        print(info["message"], flush=True)
    model = lidar_beam_model(max_range=args.max_range)
    grid = grid_for_scans(scans, resolution=args.resolution, margin=args.max_range)
    L, st = build_window_grids(scans, steps, grid, model, hit_rule=args.hit_rule)
    ev = Evidence(grid, L, st["hits"], st["passes"], {"step": info["description"]})
    states = octomap_states(scans, steps, grid, model)
    T = L.shape[0]
    n_train = max(1, T // 2)
    n_fit = max(2, int(round(0.6 * n_train)))
    val_steps = list(range(n_fit, n_train))
    test_steps = list(range(n_train, T))
    thr, eps, K = args.threshold, args.eps, args.horizons
    t_prep = time.perf_counter() - t_start
    print(f"{path.name}: {scans.n_scans} scans, {T} steps ({info['description']}), grid {grid.shape}, "
          f"fit {n_fit} / validate {len(val_steps)} / train {n_train} / test {len(test_steps)}", flush=True)

    # --- validation: choices on steps < n_train only --------------------------------------
    Lv = L[:n_train]
    priors = {}  # the GRF prior object, shared by every fit of this log
    evv = ev.steps(slice(0, n_train))
    validation = {}
    choice = {"static": None, "octomap": None}
    if val_steps:
        for name, cands in (("forgetting", FORGET), ("imac", IMAC_B), ("fremen", FREMEN)):
            res = {}
            for c in cands:
                p = baseline_predictions(name, c, Lv, None, n_fit, 1)[1]
                res[str(c)] = score_steps(p, Lv, val_steps, thr, eps)
            best = min(cands, key=lambda c: res[str(c)]["logloss"])
            choice[name] = best
            validation[name] = res
        for name in ("independent", "grf"):
            res = {}
            best, best_ll = None, math.inf
            for emission in EMISSIONS:
                for means in (MEANS if name == "grf" else (None,)):
                    t0 = time.perf_counter()
                    dm = fit_hmm(name, evv, n_fit, grid, emission, means, args, max_iter=args.val_max_iter, priors=priors)
                    dt = time.perf_counter() - t0
                    by_predictor = hmm_predictions_all(dm, evv, 1)
                    for predictor in PREDICTORS:
                        p = by_predictor[predictor][1]
                        key = (emission, means, predictor)
                        s = score_steps(p, Lv, val_steps, thr, eps)
                        s["fit_seconds"] = dt
                        res[str(key)] = s
                        if s["logloss"] < best_ll:
                            best, best_ll = key, s["logloss"]
            choice[name] = best
            validation[name] = res
            print(f"  validation {name}: " + ", ".join(f"{k} ll {v['logloss']:.4f} auc {v['auc']:.4f} ({v['fit_seconds']:.0f} s)"
                                                     for k, v in res.items()), flush=True)
        if "grf_online" in args.models:
            # the batch GRF-HMM's emission and prior means; the refit cadence validated here
            emission, means, _ = choice["grf"]
            res = {}
            for cadence in args.online_cadences:
                t0 = time.perf_counter()
                on = online_predictions(evv, n_fit, grid, emission, means, cadence, args, 1, priors=priors)
                s = score_steps(on["p"][1], Lv, val_steps, thr, eps)
                s["seconds"] = time.perf_counter() - t0
                res[str(cadence)] = s
            best = min(args.online_cadences, key=lambda c: res[str(c)]["logloss"])
            choice["grf_online"] = (emission, means, best)
            validation["grf_online"] = res
            print(f"  validation grf_online: " + ", ".join(f"{k} ll {v['logloss']:.4f} auc {v['auc']:.4f} "
                                                          f"({v['seconds']:.0f} s)" for k, v in res.items()), flush=True)
    else:
        choice.update(forgetting=0.9, imac=20.0, fremen=(0, 0.05), independent=("paper", None, "bma"),
                      grf=("paper", MEANS[0], "bma"), grf_online=("paper", MEANS[0], args.online_cadences[0]))
    print("  choices: " + ", ".join(f"{k} {v}" for k, v in choice.items() if v is not None), flush=True)

    # --- final: fit on the training steps, score the test steps ---------------------------
    preds, fit_seconds, maps, online = {}, {}, {}, {}
    for name in args.models:
        t0 = time.perf_counter()
        if name == "grf_online":
            # every step 0..T-1 fed in order; the test steps' predictions made before each is fed
            emission, means, cadence = choice[name]
            on = online_predictions(ev, n_train, grid, emission, means, cadence, args, K, priors=priors)
            preds[name] = on["p"]
            secs = on["step_seconds"]
            online = {"refit_every": cadence[0], "refit_iter": cadence[1], "refits": len(on["refit_steps"]),
                      "step_seconds": secs, "total_seconds": sum(secs),
                      "median_step_seconds": statistics.median(secs)}
        elif name in ("independent", "grf"):
            emission, means, predictor = choice[name]
            dm = fit_hmm(name, ev, n_train, grid, emission, means, args, priors=priors)
            preds[name] = hmm_predictions(dm, ev, predictor, K)
            maps[name] = dm
        else:
            preds[name] = baseline_predictions(name, choice[name], L, states, n_train, K)
        fit_seconds[name] = time.perf_counter() - t0
    mask = L[test_steps].abs() > thr
    labels = (L[test_steps] > 0)[mask]
    blocks = block_groups(grid.shape, args.block)
    groups = blocks.expand(len(test_steps), *grid.shape)[mask]
    flat = {m: preds[m][1][test_steps][mask] for m in args.models}
    boot = bootstrap_scores(flat, labels, groups, n_boot=args.n_boot, seed=args.seed, eps=eps)
    by_k = {m: {k: score_predictions(preds[m][k][test_steps][mask], labels, eps=eps) for k in preds[m]}
            for m in args.models}
    # Where the scores come from: pairs on cells the training steps saw, and the rest.
    seen_train = ev.steps(slice(0, n_train)).observed.expand(len(test_steps), *grid.shape)[mask]
    split = {}
    for part, sel in (("seen", seen_train), ("unseen", ~seen_train)):
        if int(sel.sum()) and 0 < int(labels[sel].sum()) < int(sel.sum()):
            split[part] = {m: score_predictions(flat[m][sel], labels[sel], eps=eps) for m in args.models}
    _, fremen_note = predict_fremen(L[:2], periods_from=n_train)  # the note only
    total = time.perf_counter() - t_start
    out = {
        "log": path.name.split("-corrected")[0], "scans": scans.n_scans, "steps": info, "T": T, "n_train": n_train,
        "n_fit": n_fit, "grid": list(grid.shape), "counts": counts, "choices": {k: str(v) for k, v in choice.items()},
        "validation": validation, "bootstrap": boot, "by_horizon": by_k, "fit_seconds": fit_seconds, "online": online,
        "seconds": {"prepare": t_prep, "total": total}, "n_scored": int(labels.numel()),
        "unseen_in_training": float((~ev.steps(slice(0, n_train)).observed.expand(len(test_steps), *grid.shape)[mask])
                                    .to(torch.float64).mean()),
        "fremen_note": fremen_note, "by_training_coverage": split,
    }
    print(f"  done in {total:.1f} s: " + ", ".join(
        f"{m} auc {boot['scores'][m]['auc']['value']:.4f} ll {boot['scores'][m]['logloss']['value']:.4f}"
        for m in args.models), flush=True)
    if args.figure_log and out["log"] == args.figure_log:
        out["_figure"] = (grid, {m: preds[m][1][test_steps[-1]] for m in args.models}, L[test_steps[-1]])
    return out


# --------------------------------------------------------------------------------------
# Report
# --------------------------------------------------------------------------------------
def _cell(s: dict, bold: bool) -> str:
    txt = f"{s['value']:.3f} [{s['lo']:.3f}, {s['hi']:.3f}]"
    return f"**{txt}**" if bold else txt


def _seconds(r: dict, m: str) -> str:
    """The time column: the fit and predictions [s]; online, the whole run and its median step."""
    if m == "grf_online" and r.get("online"):
        return f"{r['fit_seconds'][m]:.1f} (median step {r['online']['median_step_seconds']:.2f})"
    return f"{r['fit_seconds'][m]:.1f}"


def markdown(results: list[dict], args) -> str:
    lines = [
        f"| log (steps, scored pairs) | model | AUC | log-loss | Brier | fit [s] |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in results:
        boot = r["bootstrap"]
        win = {k: bootstrap_winner(boot, k) for k in METRICS}
        first = True
        for m in args.models:
            s = boot["scores"][m]
            head = (f"{r['log']} ({r['T']} x {r['steps']['description']}, {r['n_scored']:,})" if first else "")
            first = False
            lines.append(f"| {head} | {LABELS[m]} | " + " | ".join(_cell(s[k], win[k] == m) for k in METRICS)
                         + f" | {_seconds(r, m)} |")
        lines.append(f"| | *whole log, validation included* | | | | {r['seconds']['total']:.1f} |")
    lines.append("")
    if "grf_online" in args.models:
        lines.append(f"{LABELS['grf_online']}: every step fed in order to torchmap's OnlineMapper, each evaluation "
                     "step predicted (predict_next) before it is fed, the parameters refitted warm as steps arrive; "
                     "its time is the whole run over all steps, refits included, with the median step's beside it "
                     "(a step without a refit is the filter alone, O(cells)).")
        lines.append("")
    lines.append(f"Intervals: {int(100 * args.level)} % paired bootstrap over {args.block} x {args.block}-cell spatial "
                 f"blocks ({args.block * args.resolution:g} m), {args.n_boot} replicates, seed {args.seed}; bold only "
                 f"where the interval of the difference to every other model excludes 0.")
    lines.append("")
    lines.append("Forecast decay, log-loss of step t predicted from steps <= t - k (same scored pairs):")
    lines.append("")
    lines.append("| log | model | " + " | ".join(f"k = {k}" for k in range(1, args.horizons + 1)) + " |")
    lines.append("| --- | --- | " + " | ".join("---" for _ in range(args.horizons)) + " |")
    for r in results:
        for i, m in enumerate(args.models):
            row = r["by_horizon"][m]
            lines.append(f"| {r['log'] if i == 0 else ''} | {LABELS[m]} | "
                         + " | ".join(f"{row[k]['logloss']:.3f} / {row[k]['auc']:.3f}" for k in sorted(row)) + " |")
    lines.append("")
    lines.append("(each entry: log-loss / AUC)")
    lines.append("")
    lines.append("Scores split by whether the training steps saw the cell (log-loss / AUC; share of scored pairs):")
    lines.append("")
    lines.append("| log | part | " + " | ".join(LABELS[m] for m in args.models) + " |")
    lines.append("| --- | --- | " + " | ".join("---" for _ in args.models) + " |")
    for r in results:
        for part, sc in r.get("by_training_coverage", {}).items():
            share = (1.0 - r["unseen_in_training"]) if part == "seen" else r["unseen_in_training"]
            lines.append(f"| {r['log']} | {part} ({100 * share:.0f} %) | "
                         + " | ".join(f"{sc[m]['logloss']:.3f} / {sc[m]['auc']:.3f}" for m in args.models) + " |")
    lines.append("")
    lines.append("Choices made on the validation split (lowest validation log-loss):")
    lines.append("")
    for r in results:
        lines.append(f"- {r['log']}: " + "; ".join(f"{k} {v}" for k, v in r["choices"].items() if v != "None")
                     + (f"; {r['steps']['message']}" if r["steps"].get("message") else "")
                     + (f"; FreMEn: {r['fremen_note']}" if r.get("fremen_note") else ""))
    return "\n".join(lines) + "\n"


def figure(path: Path, fig_data, log: str, models) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid, preds, L = fig_data
    n = len(models) + 1
    cols = 4
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3.4 * rows))
    x0, x1, y0, y1 = grid.extent
    for ax in axes.flat:
        ax.axis("off")
    lab = torch.full_like(L, float("nan"))
    lab[L > 2] = 1.0
    lab[L < -2] = 0.0
    items = [("labels of the step (|L| > 2)", lab)] + [(LABELS[m], preds[m]) for m in models]
    for ax, (title, img) in zip(axes.flat, items):
        ax.axis("on")
        im = ax.imshow(img.numpy(), origin="lower", extent=(x0, x1, y0, y1), vmin=0, vmax=1, cmap="gray_r")
        ax.set_title(title, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.colorbar(im, ax=axes.ravel().tolist(), shrink=0.6, label="P(occupied)")
    fig.suptitle(f"{log}: one-step predicted occupancy of the last evaluation step")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def resolve_logs(entries: list[str], data_dirs: list[Path]) -> tuple[list[Path], list[str]]:
    """The log files that ``--logs`` entries name, and one line per entry that names none.

    Args:
        entries: log names (looked up as ``<name>-corrected.log.gz``, then ``<name>``, in each of
            ``data_dirs``), files, or folders (every ``*.log`` / ``*.log.gz`` in them, sorted)
        data_dirs: the folders a name is looked up in, in order
    Returns:
        (the files found, in the order asked, without repeats; for each entry not found, a line
        naming it and the paths looked at)
    """
    found: list[Path] = []
    missing: list[str] = []
    for entry in entries:
        path = Path(entry)
        if path.is_dir():
            hits = sorted(q for q in path.iterdir() if q.is_file() and q.name.endswith((".log", ".log.gz")))
            if not hits:
                missing.append(f"{entry}: a folder holding no *.log or *.log.gz file")
        elif path.is_file():
            hits = [path]
        elif path.suffix in (".gz", ".log") or len(path.parts) > 1:  # a path, not a name
            hits = []
            missing.append(f"{entry}: no such file")
        else:
            tried = [d / f"{entry}-corrected.log.gz" for d in data_dirs] + [d / entry for d in data_dirs]
            hits = [q for q in tried if q.is_file()][:1]
            if not hits:
                missing.append(f"{entry}: looked for {', '.join(str(q) for q in tried)}")
        found += [q for q in hits if q not in found]
    return found, missing


def _cadence(text: str) -> tuple[int, int]:
    """``"EVERY,ITER"`` -> (refit_every, refit_iter), both integers >= 1."""
    try:
        every, cap = (int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--online-cadences: {text!r} is not EVERY,ITER (two integers)") from None
    if every < 1 or cap < 1:
        raise argparse.ArgumentTypeError(f"--online-cadences: {text!r} needs EVERY >= 1 and ITER >= 1")
    return every, cap


def main(argv=None) -> int:
    """Run the benchmark; returns the exit status: 0, or 1 when a requested log was not found
    (the found ones are still run and tabled)."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--logs", nargs="*", default=list(LOGS), metavar="LOG",
                   help="log names (looked up in --data), files or folders of logs (default: the eight Radish logs)")
    p.add_argument("--data", nargs="*", type=Path, default=[DATA], metavar="DIR",
                   help="folders a log name is looked up in as NAME-corrected.log.gz (default: the repository's "
                        "data/carmen/, which holds fhw)")
    p.add_argument("--out", default="runs/carmen_benchmark")
    p.add_argument("--models", nargs="*", default=list(ALL_MODELS), choices=ALL_MODELS)
    p.add_argument("--step", default="auto", choices=("auto", "time", "scans", "passes"))
    p.add_argument("--window", type=float, default=120.0, help="window length [s]")
    p.add_argument("--scans-per-step", type=int, default=40)
    p.add_argument("--resolution", type=float, default=0.25, help="cell side [m]")
    p.add_argument("--hit-rule", default=SensorConfig().hit_rule, choices=("end", "entry"),
                   help="which cell a hit belongs to (sensor.hit_rule; default: the config's)")
    p.add_argument("--max-range", type=float, default=15.0, help="modelling max range [m]")
    p.add_argument("--threshold", type=float, default=2.0, help="|L_t| above which a cell is a label")
    p.add_argument("--eps", type=float, default=1e-6)
    p.add_argument("--lengthscale", type=float, default=1.0, help="GRF OU length-scale [m]")
    p.add_argument("--variance", type=float, default=25.0)
    p.add_argument("--max-iter", type=int, default=150)
    p.add_argument("--tol", type=float, default=1e-8)
    p.add_argument("--val-max-iter", type=int, default=40, help="iteration cap of the GRF fits on the validation split")
    p.add_argument("--horizons", type=int, default=3, help="K of the k-step forecasts")
    p.add_argument("--online-cadences", nargs="+", type=_cadence, default=list(ONLINE), metavar="EVERY,ITER",
                   help="the online GRF-HMM's candidate (refit_every, refit_iter) pairs, validated like the other "
                        "choices (default: " + " ".join(f"{a},{b}" for a, b in ONLINE) + ")")
    p.add_argument("--block", type=int, default=20, help="bootstrap block side [cells]")
    p.add_argument("--n-boot", type=int, default=1000)
    p.add_argument("--level", type=float, default=0.95)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--figure-log", default="fhw")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_default_dtype(torch.float64)
    if args.threads:
        torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    paths, missing = resolve_logs(args.logs, args.data)
    if missing:  # said again at the end; here so that a long run does not hide it
        print(f"carmen_benchmark: not found, not run: {', '.join(m.split(':')[0] for m in missing)} "
              f"(the list and where it looked come at the end)", file=sys.stderr, flush=True)
    results = []
    for path in paths:
        r = run_log(path, args)
        fig_data = r.pop("_figure", None)
        if fig_data is not None:
            figure(out / f"maps_{r['log']}.png", fig_data, r["log"], args.models)
        results.append(r)
        (out / "benchmark.json").write_text(json.dumps(results, indent=1, default=str))
    md = markdown(results, args)
    if missing:
        md += "\nRequested but not found, not run:\n\n" + "".join(f"- {line}\n" for line in missing)
    (out / "benchmark.md").write_text(md)
    print(md)
    if missing:
        print(f"carmen_benchmark: {len(missing)} of the requested logs not found (ran {len(paths)}):", file=sys.stderr)
        for line in missing:
            print(f"  {line}", file=sys.stderr)
        print("  pass the folder that holds them with --data DIR, or the files or their folder with --logs",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

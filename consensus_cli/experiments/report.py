"""`report.md` for a run folder: results, robustness and importance tables, the targets, plots and the measured
wall times, all read from the run folder (results/*.json, importance/importance.json, steps.json); every number
links to the JSON it came from."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from consensus_cli.errors import ConsensusError
from consensus_cli.evaluation.compare import compare_results
from consensus_cli.experiments.recipe import PolicySpec, Recipe, TargetSpec, replica_name
from consensus_cli.fileio import png_figure, write_text_atomic

IMPORTANCE = "importance/importance.json"


def result_path(policy: str, condition: str | None = None) -> str:
    return f"results/{policy}.json" if condition is None else f"results/robustness/{policy}__{condition}.json"


def report_inputs(recipe: Recipe) -> list[str]:
    files = [result_path(p) for p in recipe.eval_policies()]
    if recipe.robustness is not None:
        files += [result_path(p, c) for p in recipe.robust_policies() for c in recipe.robustness.conditions]
    return files + ([IMPORTANCE] if recipe.importance is not None else [])


def describe(p: PolicySpec, recipe: Recipe) -> str:
    """What a named policy is, in the paper's vocabulary."""
    def tr(name: str) -> str:
        t = recipe.trained(name)
        return f"{t.modality} {t.fusion} baseline" if t.fusion != "none" else f"{t.modality} expert (K={t.K})"

    gate = p.silence_gate()
    extra = (f", state prior divided out (strength {p.prior_strength:g})" if p.prior else "") + (
        ", " + gate.describe() if gate is not None else "")
    mods = " + ".join(recipe.trained(e).modality for e in p.experts)
    if p.kind == "expert":
        return tr(p.expert) + " alone"
    if p.kind == "manual":
        return "fixed weights " + ", ".join(f"{recipe.trained(e).modality} {w / sum(p.weights):.2g}"
                                            for e, w in zip(p.experts, p.weights)) + extra
    if p.kind == "router":
        return f"learned router ({p.variant}) on frozen {mods}{extra}"
    start = (", fine-tuned from the separately trained " + " + ".join(p.init) + " experts") if p.init else ""
    return (f"joint training of {' + '.join(p.modalities)} with "
            + (f"learned router ({p.variant})" if p.router == "learned" else "equal weights") + start)


def _load(out: Path, rel: str) -> dict | None:
    try:
        return json.loads((out / rel).read_text()) if (out / rel).is_file() else None
    except ValueError:
        return None


def _row(*cells) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"


def _head(*cols: str) -> list[str]:
    return [_row(*cols), "|" + "---|" * len(cols)]


def _num(x, fmt: str = ".3f") -> str:
    return format(x, fmt) if isinstance(x, (int, float)) else "–"


def _change(a, b) -> str:
    return f"{b - a:+.3f}" if isinstance(a, (int, float)) and isinstance(b, (int, float)) else "–"


def _fmt_params(n: int | None) -> str:
    if n is None:
        return "–"
    return f"{n / 1e6:.2f} M" if n >= 1e6 else f"{n / 1e3:.1f} k"


def _success(r: dict) -> str:
    lo, hi = r["success_ci95"]
    return f"{r['success_rate']:.2f} [{lo:.2f}, {hi:.2f}] ({round(r['success_rate'] * r['episodes'])}/{r['episodes']})"


def _compared(out: Path, files: list[str], over: list[str] = ()) -> dict | None:
    """`consensus compare`'s result for run-folder files (None: a result without episodes, or nothing to pair)."""
    try:
        return compare_results([out / f for f in files], [out / f for f in over])
    except ConsensusError:
        return None


def _mean_ci(m: dict | None, sign: str = "") -> str:
    """A compare mean (``res["a"]``, or ``res["difference"]`` with sign "+") with its interval; "–" for None."""
    return "–" if m is None else f"{m['mean']:{sign}.2f} [{m['ci95'][0]:{sign}.2f}, {m['ci95'][1]:{sign}.2f}]"


def _bar_plot(path: Path, groups: list[str], series: dict[str, list], title: str, ylabel: str = "success rate",
              ranges: list[tuple[float, float]] | None = None) -> None:
    """Bars of success per group (a method, or a robustness condition), one bar per series in each group;
    ``ranges``: error bars of a single series (a Wilson interval, or the range over training seeds)."""
    import numpy as np

    one = len(series) == 1
    width, x = 0.8 / len(series), np.arange(len(groups))
    with png_figure(path, figsize=(max(4.0, (1.1 + 0.2 * len(series)) * len(groups) + 1.5), 3.4), dpi=110) as (fig, ax):
        for i, (label, vals) in enumerate(series.items()):
            vals = [0.0 if v is None else v for v in vals]
            err = None
            if ranges is not None:  # clipped at 0: at 0 or n successes a Wilson bound can sit a rounding error past the rate
                err = [[max(0.0, v - lo) for v, (lo, _) in zip(vals, ranges)], [max(0.0, hi - v) for v, (_, hi) in zip(vals, ranges)]]
            ax.bar(x + (i - (len(series) - 1) / 2) * width, vals, width, yerr=err, capsize=4 if err else 0,
                   label=label, edgecolor="black", linewidth=0.5, **({"color": "#4c72b0"} if one else {}))
            for j, v in enumerate(vals if one else []):
                ax.text(j, v + 0.02, f"{v:.2f}", ha="center", va="bottom", fontsize=8)
        ax.set_xticks(x)
        ax.set_xticklabels(groups, rotation=20, ha="right", fontsize=8)
        ax.set_ylim(0, 1.08)
        ax.set_ylabel(ylabel)
        ax.set_title(title, fontsize=9)
        if not one:
            ax.legend(fontsize=7)


# --- targets ---------------------------------------------------------------------------------------
def evaluate_target(t: TargetSpec, out: Path, recipe: Recipe | None = None) -> dict:
    """{'value': measured number or None, 'met': bool or None, 'detail': how it was computed, 'sources': [...]}.

    'met' is None when an input was not produced, and also (with 'untestable': True) for a bound on a loss
    (``at_least <= 0``) against a policy that never succeeded on the shared seeds. A wall-time target is None
    until every step of the recipe (steps.json lists them) has run with a known time."""
    if t.kind == "wall-time":
        wt, src = wall_time(_load(out, "steps.json") or {}), ["steps.json"]
        v, nr = wt["total_s"] / 60, wt["not_run"]
        if nr:
            why = f"{len(nr)} step(s) not run ({', '.join(nr[:3])}{', ...' if len(nr) > 3 else ''})"
            return {"value": None, "met": None, "detail": f"{why}: {v:.1f} min so far", "sources": src}
        return {"value": v, "met": v <= t.at_most + 1e-9, "sources": src,
                "detail": f"every step's wall time, parallel groups once: {wt['total_s']:.0f} s = {v:.1f} min"}
    if t.kind == "success":
        return _success_target(t, out, recipe)
    s, src = _load(out, IMPORTANCE), [IMPORTANCE]
    if s is None:
        return {"value": None, "met": None, "detail": "importance not run", "sources": src}

    def imp(ref: str, what: str = ""):
        m, _, phase = ref.partition("@")
        return (s.get(f"{what}{'pre' if phase == 'pre' else 'post'}_contact") or {}).get(m)

    if t.kind == "weight":
        v = imp(t.value, "weights_")
        if not isinstance(v, (int, float)):
            return {"value": None, "met": None, "sources": src,
                    "detail": f"no consensus weight of {t.value} (a one-expert policy, or no contact in the episodes?)"}
        return {"value": v, "met": v >= t.at_least, "sources": src,
                "detail": f"mean consensus weight of {t.value.replace('@', ' ')}-contact over the analysed steps: {v:.3f}"}
    a, b = imp(t.value), imp(t.over)
    if not isinstance(a, (int, float)) or not isinstance(b, (int, float)) or b <= 0:
        return {"value": None, "met": None, "sources": src,
                "detail": f"importance {t.value} = {a}, {t.over} = {b}: no ratio (no contact in the analysed episodes?)"}
    return {"value": a / b, "met": a / b >= t.at_least, "sources": src,
            "detail": f"importance {t.value} {a:.4f} / {t.over} {b:.4f} = {a / b:.2f}"}


def _success_target(t: TargetSpec, out: Path, recipe: Recipe | None) -> dict:
    """A success target from the result files of every training seed, as `consensus compare` computes it: the
    mean success, or the mean paired difference on the evaluation seeds both ran, with its bootstrap interval."""
    def files(ref: str) -> list[str]:  # ref (policy[@condition])'s result file in each training seed
        name, _, cond = ref.partition("@")
        return [result_path(replica_name(name, r), cond or None) for r in range(recipe.replicates if recipe else 1)]

    a, b = files(t.value), files(t.over) if t.over else []
    missing = [f for f in a + b if not (out / f).is_file()]
    if missing:
        done = sum(f not in missing for f in a)
        seeds = f"{done} of {len(a)} training seeds run: " if 1 < len(a) and done < len(a) else ""
        return {"value": None, "met": None, "detail": f"{seeds}{missing[0]} not run", "sources": a + b}
    try:
        res = compare_results([out / f for f in a], [out / f for f in b])
    except ConsensusError as e:  # e.g. runs on disjoint evaluation seeds: nothing to pair, so no verdict
        return {"value": None, "met": None, "detail": str(e), "sources": a + b}
    if not b:
        m = res["a"]
        each = ", ".join(f"{s / n:.2f}" for s, n in zip(m["successes"], m["episodes"]))
        return {"value": m["mean"], "met": m["mean"] >= t.at_least - 1e-9, "ci95": m["ci95"], "sources": a,
                "detail": f"success({t.value}) = {m['mean']:.2f} over {sum(m['episodes'])} episodes"
                          + (f", mean over {len(a)} training seeds ({each})" if len(a) > 1 else "")}
    d = res["difference"]
    detail = (f"success({t.value}) - success({t.over}) = {d['mean']:+.2f} on the {sum(d['shared_episodes'])} "
              "episodes both ran" + (f", mean over {len(a)} training seeds ("
                                     + ", ".join(f"{x:+.2f}" for x in d["per_seed"]) + ")" if len(a) > 1 else ""))
    e = {"value": d["mean"], "ci95": d["ci95"], "sources": a + b, "detail": detail}
    # "loses at most X": where the reference never succeeds on the shared seeds, it has nothing to lose
    lost = [str(r) for r, wins in enumerate(d["b_shared_successes"]) if not wins] if t.at_least <= 0 else []
    if lost:
        where = f" in training seed(s) {', '.join(lost)}" if len(a) > 1 else ""
        return {**e, "met": None, "untestable": True,
                "detail": f"{detail}; {t.over} succeeded on none of the shared seeds{where}, so there is nothing to lose"}
    return {**e, "met": d["mean"] >= t.at_least - 1e-9}


def wall_time(ledger: dict) -> dict:
    """The recipe's measured wall time from its ledger (steps.json, which lists the recipe's steps as
    ``step_ids``): steps that ran in parallel count once, as their group's wall time. {'total_s', 'rows': [(step
    id, ledger entry or None, note)], 'not_run': ids without an entry}."""
    if "step_ids" not in ledger:  # the recipe never ran here
        return {"total_s": 0.0, "rows": [], "not_run": ["every step (steps.json records no run)"]}
    total, groups, rows = 0.0, {}, []
    for sid in ledger["step_ids"]:
        e = ledger.get("steps", {}).get(sid)
        note = ""
        if e is not None and e.get("group"):  # ran in parallel with others: count the group's wall time once
            groups[e["group"]] = float(e["group_wall_s"])
            note = f" (in parallel: {e['group']}, {e['group_wall_s']:.1f} s for the group)"
        elif e is not None:
            total += float(e.get("seconds") or 0.0)
        rows.append((sid, e, note))
    return {"total_s": total + sum(groups.values()), "rows": rows, "not_run": [sid for sid, e, _ in rows if e is None]}


# --- the report's sections -----------------------------------------------------------------------------
def _grouped(recipe: Recipe, names: list[str]) -> list[str]:
    """Policy names with each one's replicas right after it (the recipe runs them replicate by replicate)."""
    return [x for n in recipe.originals(names) for x in recipe.replicas(n) if x in names]


def _results(recipe: Recipe, out: Path, base: dict[str, dict]) -> list[str]:
    """The results table (filling ``base`` with the results found), the summary over training seeds, the plot."""
    ev, n = recipe.evaluate, recipe.replicates
    lines = ["## Results", "", *_head("method", "what", "success (95% CI)", "avg time (s)", "parameters",
                                     "training windows", "sub-tasks reached", "source")]
    labels, rates, cis, limit = [], [], [], None
    for name in _grouped(recipe, recipe.eval_policies()):
        rel, what = result_path(name), describe(recipe.policy(name), recipe)
        r = base[name] = _load(out, rel)
        if r is None:
            lines.append(_row(name, what, "not run", *["–"] * 5))
            continue
        limit = r.get("time_limit_s", limit)
        labels, rates, cis = labels + [name], rates + [r["success_rate"]], cis + [tuple(r["success_ci95"])]
        subtasks = ", ".join(f"{k} {v:.2f}" for k, v in (r.get("subtask_rates") or {}).items()) or "–"
        lines.append(_row(name, what, _success(r), f"{r['mean_completion_time_s']:.1f}", _fmt_params(r.get("parameters")),
                          _fmt_params(recipe.training_windows(name)), subtasks, f"[{rel}]({rel})"))
    lines += ["", "Success: Wilson 95% interval. Avg time: mean completion time in simulated seconds, "
              f"failures counted as the time limit ({limit if limit is not None else '?'} s). "
              "Parameters: all experts plus the router. Training windows: steps x batch size of every training behind the "
              "policy (its experts', its router's or joint training's). Sub-tasks: fraction of episodes that achieved "
              "each stage.", ""]
    title, ylabel = f"{recipe.task}: success per method ({ev.episodes} episodes)", "success rate (95% CI)"
    if n > 1:
        lines += [f"### Over {n} training seeds", "",
                  f"Each method trained and evaluated {n} times, with training seeds seed, seed + 1, ... (the replicas "
                  f"`<name>-r1` ... of the table above) on the same demonstrations and evaluation seeds. Range: lowest "
                  "and highest success over the seeds; a difference between methods smaller than the range is a "
                  "difference between trainings as much as between methods. 95% interval of the mean: a bootstrap "
                  "over the training seeds and the evaluation seeds.", "",
                  *_head("method", "success per training seed", "mean [95% interval]", "range", "avg time (s), mean")]
        labels, rates, cis = [], [], []
        for name in recipe.originals(recipe.eval_policies()):
            runs = [base.get(x) for x in recipe.replicas(name)]
            each = ", ".join("–" if r is None else f"{round(r['success_rate'] * r['episodes'])}/{r['episodes']}"
                             for r in runs)
            done = [r for r in runs if r is not None]
            if len(done) < len(runs):
                lines.append(_row(name, each, f"{len(done)} of {n} run", "–", "–"))
                continue
            v = [r["success_rate"] for r in done]
            labels, rates, cis = labels + [name], rates + [sum(v) / len(v)], cis + [(min(v), max(v))]
            res = _compared(out, [result_path(x) for x in recipe.replicas(name)])
            lines.append(_row(name, each, _mean_ci(res and res["a"]),
                              f"{min(v):.2f}-{max(v):.2f}",
                              f"{sum(r['mean_completion_time_s'] for r in done) / len(done):.1f}"))
        lines.append("")
        title = f"{recipe.task}: mean success over {n} training seeds ({ev.episodes} episodes each)"
        ylabel = "success rate (mean; bars: range over seeds)"
    if labels:
        _bar_plot(out / "plots" / "success.png", labels, {"success": rates}, title, ylabel, ranges=cis)
        lines += ["![success per method](plots/success.png)", ""]
    return lines


def _robustness(recipe: Recipe, out: Path, base: dict[str, dict]) -> list[str]:
    """Each policy under each condition against itself unperturbed, over training seeds too, and the plot."""
    rob, ev = recipe.robustness, recipe.evaluate
    lines = ["## Robustness", "",
             f"{rob.episodes} episodes per condition from seed {rob.seed}; delta against the same policy unperturbed"
             + (" (same seeds)." if rob.seed == ev.seed and rob.episodes == ev.episodes else ", on the seeds both ran."),
             "", *_head("condition", "perturbations", "policy", "success (95% CI)", "delta vs unperturbed", "source")]
    rates: dict[tuple[str, str], float] = {}
    pols, conds = _grouped(recipe, recipe.robust_policies()), list(rob.conditions)
    for cond, specs in rob.conditions.items():
        for name in pols:
            rel = result_path(name, cond)
            r, b, delta = _load(out, rel), base.get(name), "–"
            if r is None:
                lines.append(_row(cond, f"`{' '.join(specs)}`", name, "not run", "–", "–"))
                continue
            rates[(name, cond)] = r["success_rate"]
            if b:  # on the seeds both ran, when they share any (a 10-episode condition vs the 50-episode run)
                try:
                    d = compare_results([out / rel], [out / result_path(name)])["difference"]
                    delta = f"{d['mean']:+.2f} ({d['b_shared_successes'][0]}/{d['shared_episodes'][0]} unperturbed on these seeds)"
                except ConsensusError:  # no seed in common: the difference of the rates
                    delta = f"{r['success_rate'] - b['success_rate']:+.2f}"
            lines.append(_row(cond, f"`{' '.join(specs)}`", name, _success(r), delta, f"[{rel}]({rel})"))
    rates.update({(name, "unperturbed"): base[name]["success_rate"] for name in pols if base.get(name)})
    if recipe.replicates > 1:
        lines += ["", f"Over {recipe.replicates} training seeds, as `consensus compare` gives them: success per seed, "
                  "the mean with its 95% interval, and the mean change against the same replicas unperturbed, paired "
                  "on the seeds both ran:", "",
                  *_head("condition", "policy", "success per training seed", "mean", "mean change")]
        for c in conds:
            for name in recipe.originals(pols):
                each = ", ".join("–" if rates.get((x, c)) is None else f"{rates[(x, c)]:.2f}" for x in recipe.replicas(name))
                files = [result_path(x, c) for x in recipe.replicas(name)]
                res = None  # one compare for the mean and the change; the mean alone where nothing pairs with it
                if all((x, c) in rates for x in recipe.replicas(name)):
                    res = _compared(out, files, [result_path(x) for x in recipe.replicas(name)]) or _compared(out, files)
                lines.append(_row(c, name, each, _mean_ci(res and res["a"]),
                                  _mean_ci(res and res.get("difference"), "+")))
        means = {}  # each original's mean success per condition, over the replicates that ran it
        for name in recipe.originals(pols):
            for c in ["unperturbed"] + conds:
                v = [rates[(x, c)] for x in recipe.replicas(name) if (x, c) in rates]
                if v:
                    means[(name, c)] = sum(v) / len(v)
        pols, rates = recipe.originals(pols), means
    _bar_plot(out / "plots" / "robustness.png", ["unperturbed"] + conds,
              {p: [rates.get((p, c)) for c in ["unperturbed"] + conds] for p in pols}, "robustness")
    return lines + ["", "![robustness](plots/robustness.png)", ""]


def _importance(recipe: Recipe, out: Path) -> list[str]:
    imp, s = recipe.importance, _load(out, IMPORTANCE)
    lines = ["## Perturbation importance", ""]
    if s is None:
        return lines + [f"Not run yet: the importance step has not written {IMPORTANCE}.", ""]
    csv = (out / "importance" / "importance.csv").is_file()
    lines += [f"Policy `{imp.policy}`; Gaussian noise sigma {imp.noise_sigma} on one modality's normalized input at a "
              f"time; normalized L2 change of the action, EMA alpha {imp.ema_alpha}; {imp.episodes} episodes from "
              f"seed {imp.seed}, {imp.draws} draws. Source: [{IMPORTANCE}]({IMPORTANCE})"
              + (", per step: [importance/importance.csv](importance/importance.csv)" if csv else "") + ".", "",
              *_head("modality", "pre-contact", "post-contact", "change")]
    for label, pre, post in (("", s.get("pre_contact") or {}, s.get("post_contact") or {}),
                             ("consensus weight of ", s.get("weights_pre_contact") or {}, s.get("weights_post_contact") or {})):
        if label and len(pre) <= 1 and len(post) <= 1:  # one expert: its weight is 1 throughout
            continue
        for m in dict.fromkeys(list(pre) + list(post)):
            a, b = pre.get(m), post.get(m)
            lines.append(_row(f"{label}{m}", _num(a), _num(b), _change(a, b)))
    lines.append("")
    if (out / "importance" / "importance.png").is_file():
        lines += ["![perturbation importance](importance/importance.png)", ""]
    return lines


def _targets(recipe: Recipe, out: Path) -> list[str]:
    lines = ["## Targets (the paper's claims, as measured here)", "",
             "Measured: the point estimate, judged against the threshold, and a 95% interval as `consensus "
             "compare` gives it: a bootstrap over the evaluation seeds (paired for a difference: the same seeds) "
             "and, when the recipe has replicates, over the training seeds. An "
             "interval that spans the threshold means these episodes cannot tell whether the claim holds.", "",
             *_head("claim", "measured", "threshold", "met", "how", "source")]
    for t in recipe.targets:
        e = evaluate_target(t, out, recipe)
        diff = t.kind == "success" and t.over
        val = "–" if e["value"] is None else (f"{e['value']:+.2f}" if diff else
                                              f"{e['value']:.1f} min" if t.kind == "wall-time" else f"{e['value']:.2f}")
        if e.get("ci95") is not None and e["value"] is not None:
            lo, hi = e["ci95"]
            val += f" [{lo:+.2f}, {hi:+.2f}]" if t.over else f" [{lo:.2f}, {hi:.2f}]"
        op = "<=" if t.kind == "wall-time" else "ratio >=" if t.kind == "importance" else "difference >=" if t.over else ">="
        bound = f"{t.at_most:g} min" if t.kind == "wall-time" else f"{t.at_least:g}"
        met = "untestable" if e.get("untestable") else {True: "yes", False: "**no**", None: "not run"}[e["met"]]
        lines.append(_row(t.claim, val, f"{op} {bound}", met, e["detail"], ", ".join(f"[{x}]({x})" for x in e["sources"])))
    return lines + [""]


def write_report(recipe: Recipe, out: str | os.PathLike) -> Path:
    """Write report.md and plots/*.png into the run folder `out`; returns the report's path."""
    out = Path(out)
    ev = recipe.evaluate
    lines = [f"# {recipe.name}: results on `{recipe.task}`", ""]
    if recipe.description:
        lines += [recipe.description.strip(), ""]
    lines += [f"Recipe `{os.path.basename(recipe.path)}`; {recipe.collect.episodes} demonstrations collected from seed "
              f"{recipe.collect.seed}; evaluation on {ev.episodes} episodes, seeds {ev.seed}..{ev.seed + ev.episodes - 1} "
              f"(never collection seeds); sampler {ev.sampler} with {ev.sampler_steps} steps"
              + (f" (eta {ev.eta:g})" if ev.sampler == "ddim" else "") + f", {ev.n_action_steps} actions executed per chunk"
              + (f"; evaluation env overrides {ev.env}" if ev.env else "") + ".", ""]
    base: dict[str, dict] = {}
    lines += _results(recipe, out, base)
    base = {k: v for k, v in base.items() if v is not None}
    if recipe.robustness is not None and recipe.robustness.conditions:
        lines += _robustness(recipe, out, base)
    if recipe.importance is not None:
        lines += _importance(recipe, out)
    if recipe.targets:
        lines += _targets(recipe, out)
    lines += ["## Wall time", "",
              f"Measured on this machine ({os.cpu_count()} CPU cores visible, OMP_NUM_THREADS="
              f"{os.environ.get('OMP_NUM_THREADS', 'unset')}, {recipe.workers} training process(es)); "
              "source: [steps.json](steps.json). The report step itself is not counted.", "",
              *_head("step", "wall time (s)", "finished")]
    wt = wall_time(_load(out, "steps.json") or {"steps": {}})
    for sid, e, note in wt["rows"]:
        lines.append(f"| {sid} | not run | |" if e is None
                     else _row(sid, f"{e.get('seconds', 0):.1f}{note}", e.get("finished_at", "")))
    lines += [f"| **total** (wall) | **{wt['total_s']:.1f}** ({wt['total_s'] / 60:.1f} min) | |", "",
              f"_Generated {time.strftime('%Y-%m-%d %H:%M:%S')}._", ""]
    path = out / "report.md"
    write_text_atomic(path, "\n".join(lines))
    return path

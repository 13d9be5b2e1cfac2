"""`report.md` for a run folder: results, robustness and importance tables, plots, measured wall times.

Everything in the report is read from the run folder (results/*.json, importance/importance.json,
steps.json); every number links to the JSON it came from. Tables are built from whatever policies,
conditions and modalities the recipe names, for any task.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from consensus_cli.evaluation.compare import bootstrap_ci
from consensus_cli.experiments.recipe import PolicySpec, Recipe, TargetSpec, replica_name
from consensus_cli.fileio import atomic_path, write_text_atomic


def result_path(policy: str, condition: str | None = None) -> str:
    return f"results/{policy}.json" if condition is None else f"results/robustness/{policy}__{condition}.json"


def report_inputs(recipe: Recipe) -> list[str]:
    files = [result_path(p) for p in recipe.eval_policies()]
    if recipe.robustness is not None:
        files += [result_path(p, c) for p in recipe.robust_policies() for c in recipe.robustness.conditions]
    if recipe.importance is not None:
        files.append("importance/importance.json")
    return files


def describe(p: PolicySpec, recipe: Recipe) -> str:
    """What a named policy is, in the paper's vocabulary."""
    def tr(name: str) -> str:
        t = recipe.trained(name)
        if t.fusion != "none":
            return f"{t.modality} {t.fusion} baseline"
        return f"{t.modality} expert (K={t.K})"

    prior = f", state prior divided out (strength {p.prior_strength:g})" if p.prior else ""
    gate = p.silence_gate()
    prior += ", " + gate.describe() if gate is not None else ""
    if p.kind == "expert":
        return tr(p.expert) + " alone"
    if p.kind == "manual":
        tot = sum(p.weights)
        return "fixed weights " + ", ".join(f"{recipe.trained(e).modality} {w / tot:.2g}" for e, w in zip(p.experts, p.weights)) + prior
    if p.kind == "router":
        return f"learned router ({p.variant}) on frozen " + " + ".join(recipe.trained(e).modality for e in p.experts) + prior
    start = (", fine-tuned from the separately trained " + " + ".join(p.init) + " experts") if p.init else ""
    return (f"joint training of {' + '.join(p.modalities)} with "
            + (f"learned router ({p.variant})" if p.router == "learned" else "equal weights") + start)


def _load(out: Path, rel: str) -> dict | None:
    p = out / rel
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text())
    except ValueError:
        return None


def _fmt_params(n: int | None) -> str:
    if n is None:
        return "–"
    return f"{n / 1e6:.2f} M" if n >= 1e6 else f"{n / 1e3:.1f} k"


def _success(r: dict) -> str:
    lo, hi = r["success_ci95"]
    n = r["episodes"]
    k = round(r["success_rate"] * n)
    return f"{r['success_rate']:.2f} [{lo:.2f}, {hi:.2f}] ({k}/{n})"


def _bar_plot(path: Path, groups: list[str], series: dict[str, list], title: str, ylabel: str = "success rate",
              ranges: list[tuple[float, float]] | None = None) -> None:
    """Bars of success per group (a method, or a robustness condition), one bar per series in each group;
    ``ranges``: error bars of a single series (a Wilson interval, or the range over training seeds)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(max(4.0, (1.1 + 0.2 * len(series)) * len(groups) + 1.5), 3.4), dpi=110)
    width, x = 0.8 / len(series), np.arange(len(groups))
    for i, (label, vals) in enumerate(series.items()):
        vals = [0.0 if v is None else v for v in vals]
        err = None
        if ranges is not None:  # clipped at 0: at 0 or n successes a Wilson bound can sit a rounding error past the rate
            err = [[max(0.0, v - lo) for v, (lo, _) in zip(vals, ranges)], [max(0.0, hi - v) for v, (_, hi) in zip(vals, ranges)]]
        ax.bar(x + (i - (len(series) - 1) / 2) * width, vals, width, yerr=err, capsize=4 if err else 0,
               label=label, edgecolor="black", linewidth=0.5, **({"color": "#4c72b0"} if len(series) == 1 else {}))
        if len(series) == 1:
            for j, v in enumerate(vals):
                ax.text(j, v + 0.02, f"{v:.2f}", ha="center", va="bottom", fontsize=8)
    ax.set_xticks(x)
    ax.set_xticklabels(groups, rotation=20, ha="right", fontsize=8)
    ax.set_ylim(0, 1.08)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    if len(series) > 1:
        ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def _grouped(recipe: Recipe, names: list[str]) -> list[str]:
    """Policy names with each one's replicas right after it (the recipe runs them replicate by replicate)."""
    return [x for n in recipe.originals(names) for x in recipe.replicas(n) if x in names]


def _replicate_summary(recipe: Recipe, base: dict[str, dict]) -> dict:
    """The results over training seeds: per method, each replicate's successes, their mean and range."""
    n = recipe.replicates
    lines = [f"### Over {n} training seeds", "",
             f"Each method trained and evaluated {n} times, with training seeds seed, seed + 1, ... (the replicas "
             f"`<name>-r1` ... of the table above) on the same demonstrations and evaluation seeds. Range: lowest "
             "and highest success over the seeds; a difference between methods smaller than the range is a "
             "difference between trainings as much as between methods. 95% interval of the mean: a bootstrap "
             "over the training seeds and the evaluation seeds.", "",
             "| method | success per training seed | mean [95% interval] | range | avg time (s), mean |",
             "|---|---|---|---|---|"]
    labels, means, ranges = [], [], []
    for name in recipe.originals(recipe.eval_policies()):
        runs = [base.get(x) for x in recipe.replicas(name)]
        each = ", ".join("–" if r is None else f"{round(r['success_rate'] * r['episodes'])}/{r['episodes']}" for r in runs)
        done = [r for r in runs if r is not None]
        if len(done) < len(runs):
            lines.append(f"| {name} | {each} | {len(done)} of {n} run | – | – |")
            continue
        v = [r["success_rate"] for r in done]
        m = sum(v) / len(v)
        labels.append(name)
        means.append(m)
        ranges.append((min(v), max(v)))
        tm = sum(r["mean_completion_time_s"] for r in done) / len(done)
        lo, hi = bootstrap_ci([_outcomes(r) for r in done])
        lines.append(f"| {name} | {each} | {m:.2f} [{lo:.2f}, {hi:.2f}] | {min(v):.2f}-{max(v):.2f} | {tm:.1f} |")
    return {"lines": lines + [""], "labels": labels, "means": means, "ranges": ranges}


def _mean_rates(recipe: Recipe, pols: list[str], conds: list[str], rates: dict) -> tuple[list[str], dict]:
    """(original policies, their mean success per condition over the replicates that ran it)."""
    originals = recipe.originals(pols)
    means = {}
    for name in originals:
        for c in conds:
            v = [rates[(x, c)] for x in recipe.replicas(name) if (x, c) in rates]
            if v:
                means[(name, c)] = sum(v) / len(v)
    return originals, means


def _robust_summary(recipe: Recipe, pols: list[str], conds: list[str], rates: dict, deltas: dict) -> list[str]:
    """Robustness over training seeds: per condition and policy, each replicate's success and the mean change."""
    lines = ["", f"Over {recipe.replicates} training seeds (success per seed; mean change against the same replicas "
             "unperturbed, on the seeds both ran):", "",
             "| condition | policy | success per training seed | mean | mean change |", "|---|---|---|---|---|"]
    for c in conds:
        for name in recipe.originals(pols):
            reps = recipe.replicas(name)
            v = [rates.get((x, c)) for x in reps]
            d = [deltas.get((x, c)) for x in reps]
            each = ", ".join("–" if x is None else f"{x:.2f}" for x in v)
            if any(x is None for x in v):
                lines.append(f"| {c} | {name} | {each} | – | – |")
                continue
            ch = "–" if any(x is None for x in d) else f"{sum(d) / len(d):+.2f}"
            lines.append(f"| {c} | {name} | {each} | {sum(v) / len(v):.2f} | {ch} |")
    return lines


def _per_seed(r: dict) -> dict[int, bool]:
    return {int(e["seed"]): bool(e["success"]) for e in r.get("per_episode", [])}


def _outcomes(r: dict) -> list[float]:
    """Each episode's success as 0/1 (a result without episodes: its rate, as one value), for the bootstrap."""
    return [float(x) for x in _per_seed(r).values()] or [float(r["success_rate"])]


def _success_ref(out: Path, ref: str) -> tuple[str, dict | None]:
    name, _, cond = ref.partition("@")
    rel = result_path(name, cond or None)
    return rel, _load(out, rel)


def evaluate_target(t: TargetSpec, out: Path, recipe: Recipe | None = None) -> dict:
    """{'value': measured number or None, 'met': bool or None, 'detail': how it was computed, 'sources': [...]}.

    'met' is None when an input was not produced, and also (with 'untestable': True) for a bound on a loss
    (``at_least <= 0``) against a policy that never succeeded on the shared seeds. A wall-time target is None
    until every step of the recipe (steps.json lists them) has run with a known time."""
    if t.kind == "wall-time":
        wt = wall_time(_load(out, "steps.json") or {})
        v = wt["total_s"] / 60
        src = ["steps.json"]
        if wt["not_run"]:
            why = f"{len(wt['not_run'])} step(s) not run ({', '.join(wt['not_run'][:3])}{', ...' if len(wt['not_run']) > 3 else ''})"
            return {"value": None, "met": None, "detail": f"{why}: {v:.1f} min so far", "sources": src}
        return {"value": v, "met": v <= t.at_most + 1e-9, "sources": src,
                "detail": f"every step's wall time, parallel groups once: {wt['total_s']:.0f} s = {v:.1f} min"}
    if t.kind == "success":
        n = recipe.replicates if recipe is not None else 1
        if n == 1:
            return _success_target(t, out, t.value, t.over)
        return _replicated_target(t, out, recipe)
    rel = "importance/importance.json"
    s = _load(out, rel)
    if s is None:
        return {"value": None, "met": None, "detail": "importance not run", "sources": [rel]}

    def imp(ref: str, what: str = ""):
        m, _, phase = ref.partition("@")
        return (s.get(f"{what}{'pre' if phase == 'pre' else 'post'}_contact") or {}).get(m)

    if t.kind == "weight":
        v = imp(t.value, "weights_")
        if not isinstance(v, (int, float)):
            return {"value": None, "met": None, "sources": [rel],
                    "detail": f"no consensus weight of {t.value} (a one-expert policy, or no contact in the episodes?)"}
        return {"value": v, "met": v >= t.at_least, "sources": [rel],
                "detail": f"mean consensus weight of {t.value.replace('@', ' ')}-contact over the analysed steps: {v:.3f}"}

    a, b = imp(t.value), imp(t.over)
    if not isinstance(a, (int, float)) or not isinstance(b, (int, float)) or b <= 0:
        return {"value": None, "met": None, "sources": [rel],
                "detail": f"importance {t.value} = {a}, {t.over} = {b}: no ratio (no contact in the analysed episodes?)"}
    v = a / b
    return {"value": v, "met": v >= t.at_least, "detail": f"importance {t.value} {a:.4f} / {t.over} {b:.4f} = {v:.2f}",
            "sources": [rel]}


def _success_target(t: TargetSpec, out: Path, value: str, over: str) -> dict:
    """A success target on one pair of references (policy or policy@condition)."""
    rel_v, rv = _success_ref(out, value)
    if rv is None:
        return {"value": None, "met": None, "detail": f"{value} not run", "sources": [rel_v]}
    if not over:
        v = float(rv["success_rate"])
        return {"value": v, "met": v >= t.at_least, "detail": f"success({value}) = {v:.2f} over {rv['episodes']} episodes",
                "sources": [rel_v], "ci95": tuple(rv["success_ci95"]) if "success_ci95" in rv else None,
                "outcomes": _outcomes(rv)}
    rel_o, ro = _success_ref(out, over)
    if ro is None:
        return {"value": None, "met": None, "detail": f"{over} not run", "sources": [rel_v, rel_o]}
    sv, so = _per_seed(rv), _per_seed(ro)
    common = sorted(set(sv) & set(so))
    paired = [float(sv[k]) - float(so[k]) for k in common]
    if common:  # compare on the same configurations (e.g. a 10-episode condition vs the 50-episode run)
        a, b = (sum(d[k] for k in common) / len(common) for d in (sv, so))
        n = f"the {len(common)} seeds both ran"
    else:
        a, b = float(rv["success_rate"]), float(ro["success_rate"])
        n = "different seeds"
    v = a - b
    ci = {"outcomes": paired, "ci95": bootstrap_ci([paired]) if paired else None}
    detail = f"success({value}) {a:.2f} - success({over}) {b:.2f} = {v:+.2f} on {n}"
    if t.at_least <= 0 and b == 0:  # "loses at most X": a policy that never succeeds has nothing to lose
        return {"value": v, "met": None, "untestable": True, "sources": [rel_v, rel_o], **ci,
                "detail": f"{detail}; {over} succeeded on none of them, so there is nothing to lose"}
    return {"value": v, "met": v >= t.at_least - 1e-9, "detail": detail, "sources": [rel_v, rel_o], **ci}


def _replicated_target(t: TargetSpec, out: Path, recipe: Recipe) -> dict:
    """A success target over training seeds: each replicate's value as for one, and the claim judged on their mean."""
    def ref(x: str, r: int) -> str:
        name, at, cond = x.partition("@")
        return replica_name(name, r) + at + cond if x else ""

    per = [_success_target(t, out, ref(t.value, r), ref(t.over, r)) for r in range(recipe.replicates)]
    sources = [x for e in per for x in e["sources"]]
    done = [e["value"] for e in per if e["value"] is not None]
    if len(done) < len(per):
        return {"value": None, "met": None, "sources": sources,
                "detail": f"{len(done)} of {len(per)} training seeds run: " + "; ".join(e["detail"] for e in per)}
    v = sum(done) / len(done)
    groups = [e.get("outcomes") or [] for e in per]
    ci = {"ci95": bootstrap_ci(groups) if all(groups) else None}
    each = ", ".join(f"{x:+.2f}" if t.over else f"{x:.2f}" for x in done)
    detail = f"mean over {len(done)} training seeds ({each})"
    lost = [str(r) for r, e in enumerate(per) if e.get("untestable")]
    if lost:
        return {"value": v, "met": None, "untestable": True, "sources": sources, **ci,
                "detail": f"{detail}; {t.over} succeeded on none of the shared seeds in replicate(s) {', '.join(lost)}, "
                          "so there is nothing to lose"}
    return {"value": v, "met": v >= t.at_least - 1e-9, "detail": f"{detail}; the first: {per[0]['detail']}",
            "sources": sources, **ci}

def _subtasks(r: dict) -> str:
    st = r.get("subtask_rates") or {}
    return ", ".join(f"{k} {v:.2f}" for k, v in st.items()) or "–"


def wall_time(ledger: dict) -> dict:
    """The recipe's measured wall time from its ledger (steps.json, which lists the recipe's steps as
    ``step_ids``): steps that ran in parallel count once, as their group's wall time. {'total_s', 'rows': [(step
    id, ledger entry or None, note)], 'not_run': ids without an entry}."""
    if "step_ids" not in ledger:  # the recipe never ran here
        return {"total_s": 0.0, "rows": [], "not_run": ["every step (steps.json records no run)"]}
    total, groups, rows, not_run = 0.0, {}, [], []
    for sid in ledger["step_ids"]:
        e = ledger.get("steps", {}).get(sid)
        note = ""
        if e is None:
            not_run.append(sid)
        elif e.get("group"):  # ran in parallel with others: count the group's wall time once
            groups[e["group"]] = float(e["group_wall_s"])
            note = f" (in parallel: {e['group']}, {e['group_wall_s']:.1f} s for the group)"
        else:
            total += float(e.get("seconds") or 0.0)
        rows.append((sid, e, note))
    return {"total_s": total + sum(groups.values()), "rows": rows, "not_run": not_run}


def write_report(recipe: Recipe, out: str | os.PathLike) -> Path:
    """Write report.md and plots/*.png into the run folder `out`; returns the report's path."""
    out = Path(out)
    ledger = _load(out, "steps.json") or {"steps": {}}
    ev = recipe.evaluate
    lines = [f"# {recipe.name}: results on `{recipe.task}`", ""]
    if recipe.description:
        lines += [recipe.description.strip(), ""]
    lines += [f"Recipe `{os.path.basename(recipe.path)}`; {recipe.collect.episodes} demonstrations collected from seed "
              f"{recipe.collect.seed}; evaluation on {ev.episodes} episodes, seeds {ev.seed}..{ev.seed + ev.episodes - 1} "
              f"(never collection seeds); sampler {ev.sampler} with {ev.sampler_steps} steps"
              + (f" (eta {ev.eta:g})" if ev.sampler == "ddim" else "") + ", "
              f"{ev.n_action_steps} actions executed per chunk"
              + (f"; evaluation env overrides {ev.env}" if ev.env else "") + ".", ""]

    # results
    lines += ["## Results", "",
              "| method | what | success (95% CI) | avg time (s) | parameters | training windows | sub-tasks reached | source |",
              "|---|---|---|---|---|---|---|---|"]
    labels, rates, cis = [], [], []
    base: dict[str, dict] = {}
    limit = None
    for name in _grouped(recipe, recipe.eval_policies()):
        rel = result_path(name)
        r = _load(out, rel)
        what = describe(recipe.policy(name), recipe)
        if r is None:
            lines.append(f"| {name} | {what} | not run | – | – | – | – | – |")
            continue
        base[name] = r
        limit = r.get("time_limit_s", limit)
        labels.append(name)
        rates.append(r["success_rate"])
        cis.append(tuple(r["success_ci95"]))
        lines.append(f"| {name} | {what} | {_success(r)} | {r['mean_completion_time_s']:.1f} | "
                     f"{_fmt_params(r.get('parameters'))} | {_fmt_params(recipe.training_windows(name))} | "
                     f"{_subtasks(r)} | [{rel}]({rel}) |")
    lines += ["", "Success: Wilson 95% interval. Avg time: mean completion time in simulated seconds, "
              f"failures counted as the time limit ({limit if limit is not None else '?'} s). "
              "Parameters: all experts plus the router. Training windows: steps x batch size of every training behind the "
              "policy (its experts', its router's or joint training's). Sub-tasks: fraction of episodes that achieved each stage.", ""]
    if recipe.replicates > 1:
        summary = _replicate_summary(recipe, base)
        lines += summary["lines"]
        labels, rates, cis = summary["labels"], summary["means"], summary["ranges"]
    if labels:
        if recipe.replicates > 1:
            title = f"{recipe.task}: mean success over {recipe.replicates} training seeds ({ev.episodes} episodes each)"
            ylabel = "success rate (mean; bars: range over seeds)"
        else:
            title, ylabel = f"{recipe.task}: success per method ({ev.episodes} episodes)", "success rate (95% CI)"
        _bar_plot(out / "plots" / "success.png", labels, {"success": rates}, title, ylabel, ranges=cis)
        lines += ["![success per method](plots/success.png)", ""]

    # robustness
    rob = recipe.robustness
    if rob is not None and rob.conditions:
        lines += ["## Robustness", "",
                  f"{rob.episodes} episodes per condition from seed {rob.seed}; delta against the same policy unperturbed"
                  + (" (same seeds)." if rob.seed == ev.seed and rob.episodes == ev.episodes else
                     ", on the seeds both ran."), "",
                  "| condition | perturbations | policy | success (95% CI) | delta vs unperturbed | source |",
                  "|---|---|---|---|---|---|"]
        rates_rc: dict[tuple[str, str], float] = {}
        deltas_rc: dict[tuple[str, str], float] = {}  # against the same policy unperturbed, on the seeds both ran
        pols = _grouped(recipe, recipe.robust_policies())
        for cond, specs in rob.conditions.items():
            for name in pols:
                rel = result_path(name, cond)
                r = _load(out, rel)
                if r is None:
                    lines.append(f"| {cond} | `{' '.join(specs)}` | {name} | not run | – | – |")
                    continue
                rates_rc[(name, cond)] = r["success_rate"]
                b = base.get(name)
                delta = "–"
                if b:  # on the seeds both ran, when they share any (a 10-episode condition vs the 50-episode run)
                    sr, sb = _per_seed(r), _per_seed(b)
                    common = sorted(set(sr) & set(sb))
                    if common:
                        d = (sum(sr[k] for k in common) - sum(sb[k] for k in common)) / len(common)
                        delta = f"{d:+.2f} ({sum(sb[k] for k in common)}/{len(common)} unperturbed on these seeds)"
                    else:
                        d = r["success_rate"] - b["success_rate"]
                        delta = f"{d:+.2f}"
                    deltas_rc[(name, cond)] = d
                lines.append(f"| {cond} | `{' '.join(specs)}` | {name} | {_success(r)} | {delta} | [{rel}]({rel}) |")
        for name in pols:
            if name in base:
                rates_rc[(name, "unperturbed")] = base[name]["success_rate"]
        conds = ["unperturbed"] + list(rob.conditions)
        if recipe.replicates > 1:
            lines += _robust_summary(recipe, pols, list(rob.conditions), rates_rc, deltas_rc)
            pols, rates_rc = _mean_rates(recipe, pols, conds, rates_rc)
        _bar_plot(out / "plots" / "robustness.png", conds, {p: [rates_rc.get((p, c)) for c in conds] for p in pols},
                  "robustness")
        lines += ["", "![robustness](plots/robustness.png)", ""]

    # importance
    imp = recipe.importance
    if imp is not None:
        lines += ["## Perturbation importance", ""]
        s = _load(out, "importance/importance.json")
        if s is None:
            lines += ["Not available: the importance step has not produced importance/importance.json "
                      "(see the run's log: the analysis module may not be installed yet).", ""]
        else:
            pre, post = s.get("pre_contact") or {}, s.get("post_contact") or {}
            mods = list(dict.fromkeys(list(pre) + list(post)))
            lines += [f"Policy `{imp.policy}`; Gaussian noise sigma {imp.noise_sigma} on one modality's normalized input at a "
                      f"time; normalized L2 change of the action, EMA alpha {imp.ema_alpha}; {imp.episodes} episodes from "
                      f"seed {imp.seed}, {imp.draws} draws. Source: [importance/importance.json](importance/importance.json)"
                      + (", per step: [importance/importance.csv](importance/importance.csv)"
                         if (out / "importance" / "importance.csv").is_file() else "") + ".", "",
                      "| modality | pre-contact | post-contact | change |", "|---|---|---|---|"]
            for m in mods:
                a, b = pre.get(m), post.get(m)
                ch = f"{b - a:+.3f}" if isinstance(a, (int, float)) and isinstance(b, (int, float)) else "–"
                fa = f"{a:.3f}" if isinstance(a, (int, float)) else "–"
                fb = f"{b:.3f}" if isinstance(b, (int, float)) else "–"
                lines.append(f"| {m} | {fa} | {fb} | {ch} |")
            wpre, wpost = s.get("weights_pre_contact") or {}, s.get("weights_post_contact") or {}
            for m in dict.fromkeys(list(wpre) + list(wpost)) if len(wpre) > 1 or len(wpost) > 1 else ():
                a, b = wpre.get(m), wpost.get(m)
                f = lambda x: f"{x:.3f}" if isinstance(x, (int, float)) else "–"  # noqa: E731
                ch = f"{b - a:+.3f}" if isinstance(a, (int, float)) and isinstance(b, (int, float)) else "–"
                lines.append(f"| consensus weight of {m} | {f(a)} | {f(b)} | {ch} |")
            lines.append("")
            if (out / "importance" / "importance.png").is_file():
                lines += ["![perturbation importance](importance/importance.png)", ""]

    # the paper's claims
    if recipe.targets:
        lines += ["## Targets (the paper's claims, as measured here)", "",
                  "Measured: the point estimate, judged against the threshold, and a 95% interval: Wilson for the "
                  "success rate of one training; otherwise a bootstrap over the evaluation seeds (paired for a "
                  "difference: the same seeds) and, when the recipe has replicates, over the training seeds. An "
                  "interval that spans the threshold means these episodes cannot tell whether the claim holds.", "",
                  "| claim | measured | threshold | met | how | source |", "|---|---|---|---|---|---|"]
        for t in recipe.targets:
            e = evaluate_target(t, out, recipe)
            val = "–" if e["value"] is None else (f"{e['value']:+.2f}" if t.kind == "success" and t.over else
                                                  f"{e['value']:.1f} min" if t.kind == "wall-time" else f"{e['value']:.2f}")
            if e.get("ci95") is not None and e["value"] is not None:
                lo, hi = e["ci95"]
                val += f" [{lo:+.2f}, {hi:+.2f}]" if t.over else f" [{lo:.2f}, {hi:.2f}]"
            op = ("<=" if t.kind == "wall-time" else "ratio >=" if t.kind == "importance" else "difference >=" if t.over else ">=")
            bound = f"{t.at_most:g} min" if t.kind == "wall-time" else f"{t.at_least:g}"
            met = "untestable" if e.get("untestable") else {True: "yes", False: "**no**", None: "not run"}[e["met"]]
            src = ", ".join(f"[{x}]({x})" for x in e["sources"])
            lines.append(f"| {t.claim} | {val} | {op} {bound} | {met} | {e['detail']} | {src} |")
        lines.append("")

    # wall time
    lines += ["## Wall time", "",
              f"Measured on this machine ({os.cpu_count()} CPU cores visible, OMP_NUM_THREADS="
              f"{os.environ.get('OMP_NUM_THREADS', 'unset')}, {recipe.workers} training process(es)); "
              "source: [steps.json](steps.json). The report step itself is not counted.", "",
              "| step | wall time (s) | finished |", "|---|---|---|"]
    wt = wall_time(ledger)
    for sid, e, note in wt["rows"]:
        lines.append(f"| {sid} | not run | |" if e is None else f"| {sid} | {e.get('seconds', 0):.1f}{note} | {e.get('finished_at', '')} |")
    total = wt["total_s"]
    lines += [f"| **total** (wall) | **{total:.1f}** ({total / 60:.1f} min) | |", "",
              f"_Generated {time.strftime('%Y-%m-%d %H:%M:%S')}._", ""]
    path = out / "report.md"
    write_text_atomic(path, "\n".join(lines))
    return path

"""Compare rollout results: one method's success over its training seeds, or two methods' difference,
paired on the evaluation seeds both ran, with a bootstrap interval.

A method is a list of result files (`consensus rollout --out`), one per training seed; two methods are
paired file by file (the i-th training seed of each, or one reference file against every file of the other),
and within a pair episode by episode on the evaluation seeds both ran. The interval resamples the training
seeds and, within each, the evaluation seeds, so it shows how far two trainings of one method spread, which
a Wilson interval over one training's episodes does not. Sides of different sizes (three trainings of one
method, two of the other) are compared every file against every file on the evaluation seeds all of them ran:
the difference of the two methods' means, its interval resampling each side's trainings on its own and the
evaluation seeds once for both, so the episodes stay paired.

One training's episodes may lie in several files (the first 20 seeds in the run folder, 40 more rolled out
later): join them with '+', ``results/a.json+more/a.json``, and they count as one file of that training. The
joined files must be of the same task, perturbations and time limit, and agree on any seed they share.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Sequence

import numpy as np

from consensus_cli.errors import ConsensusError


def bootstrap_ci(groups: Sequence[Sequence[float]], draws: int = 2000, seed: int = 0) -> tuple[float, float]:
    """95% percentile interval of the mean of group means, resampling groups (training seeds, when there
    are several) and, within each, the values (per evaluation seed: a success, or a paired difference of two)
    with replacement. Seeded, so the same inputs give the same interval."""
    rng = np.random.default_rng(seed)
    arrays = [np.asarray(g, dtype=float) for g in groups]
    if not arrays or any(a.size == 0 for a in arrays):
        raise ValueError("bootstrap_ci needs at least one value in every group")
    pick = rng.integers(0, len(arrays), size=(draws, len(arrays))) if len(arrays) > 1 else np.zeros((draws, 1), int)
    means = np.zeros(draws)
    for j in range(pick.shape[1]):
        for g, a in enumerate(arrays):
            rows = pick[:, j] == g
            if rows.any():
                means[rows] += a[rng.integers(0, a.size, size=(int(rows.sum()), a.size))].mean(axis=1)
    lo, hi = np.percentile(means / pick.shape[1], [2.5, 97.5])
    return float(lo), float(hi)


def bootstrap_diff_ci(a: np.ndarray, b: np.ndarray, draws: int = 2000, seed: int = 0) -> tuple[float, float]:
    """95% percentile interval of mean(A) - mean(B) for success matrices (training seeds x shared evaluation
    seeds): each draw resamples A's rows and B's rows on their own and the evaluation seeds (columns) once for
    both, so every draw compares the two methods on the same configurations. Seeded."""
    rng = np.random.default_rng(seed)
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1] or 0 in a.shape + b.shape:
        raise ValueError("bootstrap_diff_ci needs two non-empty matrices over the same evaluation seeds")
    diffs = np.empty(draws)
    for d in range(draws):
        cols = rng.integers(0, a.shape[1], a.shape[1])
        diffs[d] = (a[rng.integers(0, len(a), len(a))][:, cols].mean()
                    - b[rng.integers(0, len(b), len(b))][:, cols].mean())
    lo, hi = np.percentile(diffs, [2.5, 97.5])
    return float(lo), float(hi)


def read_result(path: str | os.PathLike) -> dict:
    """A rollout result file's content, checked to hold per-episode seeds and successes; a clear error for
    anything else."""
    path = Path(path)
    if not path.is_file():
        raise ConsensusError(f"'{path}' does not exist: pass the JSON that `consensus rollout --out` wrote")
    try:
        doc = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError):
        raise ConsensusError(f"'{path}' is not JSON: pass the JSON that `consensus rollout --out` wrote") from None
    eps = doc.get("per_episode") if isinstance(doc, dict) else None
    if not isinstance(eps, list) or not eps or not all(isinstance(e, dict) and "seed" in e and "success" in e for e in eps):
        raise ConsensusError(f"'{path}' is not a rollout result (no per_episode list of seeds and successes): "
                             "pass the JSON that `consensus rollout --out` wrote")
    return doc


def joined_files(entry: str | os.PathLike) -> list[str]:
    """The files of one training's entry: the path itself, or the parts of ``a.json+b.json`` (a path that exists
    as it is written is never split)."""
    text = os.fspath(entry)
    return [text] if "+" not in text or Path(text).is_file() else text.split("+")


def read_outcomes(entry: str | os.PathLike) -> tuple[str, dict[int, bool]]:
    """(task, {evaluation seed: success}) of one training: a rollout result file, or several joined with '+'."""
    parts = joined_files(entry)
    if any(not x for x in parts):
        raise ConsensusError(f"'{entry}' has an empty part: join result files as a.json+b.json")
    joined, setting = {}, None
    for part in parts:
        doc = read_result(part)
        mine = (str(doc.get("task", "")), doc.get("perturbations", []), doc.get("time_limit_s"))
        if setting is not None and mine != setting:
            raise ConsensusError(f"'{part}' was rolled out on another task, perturbations or time limit than "
                                 f"'{parts[0]}' ({mine[0]}, {mine[1] or 'unperturbed'}, {mine[2]} s against "
                                 f"{setting[0]}, {setting[1] or 'unperturbed'}, {setting[2]} s): join runs of one "
                                 "setting only")
        setting = mine
        outcomes = {int(e["seed"]): bool(e["success"]) for e in doc["per_episode"]}
        clash = next((k for k, ok in outcomes.items() if k in joined and joined[k] != ok), None)
        if clash is not None:
            raise ConsensusError(f"'{part}' and an earlier file of '{entry}' disagree on seed {clash}: join the "
                                 "results of one policy only")
        joined.update(outcomes)
    return setting[0], joined


def _method(files: Sequence[str | os.PathLike]) -> tuple[dict, list[dict[int, bool]]]:
    """(a method's summary over its files, each file's outcomes by evaluation seed)."""
    runs = [read_outcomes(f) for f in files]
    outcomes = [o for _, o in runs]
    rates = [sum(o.values()) / len(o) for o in outcomes]
    return {"files": [str(f) for f in files], "task": runs[0][0],
            "successes": [sum(o.values()) for o in outcomes], "episodes": [len(o) for o in outcomes],
            "mean": float(np.mean(rates)), "ci95": bootstrap_ci([[float(x) for x in o.values()] for o in outcomes])}, outcomes


def compare_results(a: Sequence[str | os.PathLike], b: Sequence[str | os.PathLike] = ()) -> dict:
    """Method A's success over its files (training seeds) and, given B, the paired difference A - B: its mean,
    interval, each pair's difference (``per_seed``), shared episodes and B's successes on them
    (``b_shared_successes``), and the episodes only A or only B succeeded on."""
    if not a:
        raise ConsensusError("give at least one rollout result file")
    ma, outs_a = _method(a)
    res = {"a": ma}
    if b:
        mb, outs_b = _method(b)
        tasks = {ma["task"], mb["task"]} - {""}
        if len(tasks) > 1:
            raise ConsensusError(f"the results are of different tasks ({', '.join(sorted(tasks))}): compare runs of one task")
        res["b"] = mb
        res["difference"] = (_paired(a, b, outs_a, outs_b) if len(b) in (1, len(a))
                             else _every_pair(a, b, outs_a, outs_b))
    return res


def _paired(a, b, outs_a, outs_b) -> dict:
    """A - B file by file: the i-th of each side, or every A file against a single B file."""
    design = "in order" if len(b) == len(a) else "one reference"
    if len(b) == 1:  # one reference file against every file of A
        b, outs_b = list(b) * len(a), outs_b * len(a)
    diffs, only_a, only_b, common_n, b_wins = [], 0, 0, [], []
    for fa, fb, oa, ob in zip(a, b, outs_a, outs_b):
        common = sorted(set(oa) & set(ob))
        if not common:
            raise ConsensusError(f"'{fa}' and '{fb}' share no evaluation seed: roll both out with the same --seed")
        diffs.append([float(oa[k]) - float(ob[k]) for k in common])
        only_a += sum(oa[k] and not ob[k] for k in common)
        only_b += sum(ob[k] and not oa[k] for k in common)
        common_n.append(len(common))
        b_wins.append(sum(ob[k] for k in common))
    return {"design": design, "mean": float(np.mean([np.mean(d) for d in diffs])), "ci95": bootstrap_ci(diffs),
            "per_seed": [float(np.mean(d)) for d in diffs], "shared_episodes": common_n,
            "b_shared_successes": b_wins, "only_a": only_a, "only_b": only_b}


def _every_pair(a, b, outs_a, outs_b) -> dict:
    """A - B for sides of different sizes: every A file against every B file, on the seeds all of them ran."""
    common = sorted(set.intersection(*(set(o) for o in list(outs_a) + list(outs_b))))
    if not common:
        raise ConsensusError(f"the {len(a)} + {len(b)} result files share no evaluation seed: roll every one out "
                             "with the same --seed")
    ma = np.array([[float(o[k]) for k in common] for o in outs_a])
    mb = np.array([[float(o[k]) for k in common] for o in outs_b])
    pairs = [float((x - y).mean()) for x in ma for y in mb]
    return {"design": "every pair", "mean": float(ma.mean() - mb.mean()), "ci95": bootstrap_diff_ci(ma, mb),
            "per_seed": pairs, "shared_episodes": [len(common)] * len(pairs),
            "b_shared_successes": [int(y.sum()) for _ in ma for y in mb],
            "only_a": int(sum(((x > y).sum()) for x in ma for y in mb)),
            "only_b": int(sum(((y > x).sum()) for x in ma for y in mb))}

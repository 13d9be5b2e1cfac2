"""Sharded evaluation: ``--shard I/N`` runs one share of a rollout's (or an importance analysis') seeds, and
``consensus merge`` joins the N shards into exactly the file one unsharded run writes.

The split. The seed list seed .. seed+E-1 is cut into N contiguous blocks, shard I (0-based, 0 <= I < N)
taking episodes ``I*E//N`` up to ``(I+1)*E//N`` (block sizes differ by at most one). Contiguous, not strided:
each shard's file is then an ordinary result over a contiguous seed range (its ``seeds`` is [start, stop) as
in any rollout file), usable on its own (``compare`` reads it), and I is what a SLURM array task id or a
torchrun RANK already is. Every episode depends on its own seed alone (the env is reset and the policy's
sampler reseeded per episode; lockstep and serial give the same bits), so a shard's episodes are the same
bits as those episodes in one unsharded run on the same kind of device. ``-p reposition`` couples
consecutive episodes and cannot be sharded.

The shard record. A shard's file is what an unsharded run writes for its own episodes plus a last key
``shard``: {index, count, scheme, all_seeds [start, stop), episodes (all of them), seeds [start, stop) (its
own), policy_sha256, device}. ``merge`` checks that the shards agree (policy content, task, perturbations,
time limit, seed list, count, device type), that every index 0..N-1 is there once and that each shard holds
exactly its block; then it rebuilds the summary from the per-seed results in seed order with the same code
the rollout command writes with (:func:`rollout_result`), so the merged file is byte for byte the unsharded
run's. Importance shards are folders (importance.csv, .json, .png); their CSV rows are read back (floats as
Python writes them, which round-trip exactly) and the unsharded folder's three files are rewritten from all
rows by the writer :func:`~consensus_cli.evaluation.importance.write_importance` that a run uses.

``--shard auto`` takes I/N from the launcher: RANK / WORLD_SIZE (torchrun), else SLURM_ARRAY_TASK_ID and
SLURM_ARRAY_TASK_COUNT (minus SLURM_ARRAY_TASK_MIN), else SLURM_PROCID / SLURM_NTASKS (srun). An --out with
``{shard}`` in it gets ``IofN`` there, so every rank writes its own file.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

from consensus_cli.errors import ConsensusError

SCHEME = "contiguous"


@dataclass(frozen=True)
class Shard:
    index: int  # 0-based
    count: int

    def __str__(self) -> str:
        return f"{self.index}/{self.count}"

    @property
    def tag(self) -> str:
        """What ``{shard}`` in an --out path becomes: e.g. 0of4."""
        return f"{self.index}of{self.count}"

    def block(self, episodes: int) -> tuple[int, int]:
        """The [lo, hi) episode indices of this shard among `episodes`."""
        return self.index * episodes // self.count, (self.index + 1) * episodes // self.count


def _from_env(name: Callable[[str], str]) -> Shard:
    env = os.environ
    where = f"{name('shard')} auto"
    for idx, cnt, minus in (("RANK", "WORLD_SIZE", None), ("SLURM_ARRAY_TASK_ID", "SLURM_ARRAY_TASK_COUNT",
                                                               "SLURM_ARRAY_TASK_MIN"),
                            ("SLURM_PROCID", "SLURM_NTASKS", None)):
        if idx in env and cnt in env:
            try:
                i, n = int(env[idx]) - (int(env.get(minus, 0)) if minus else 0), int(env[cnt])
            except ValueError:
                raise ConsensusError(f"{where}: {idx}={env[idx]!r} / {cnt}={env[cnt]!r} are not integers") from None
            return _checked(i, n, f"{where} ({idx}/{cnt})")
    raise ConsensusError(f"{where}: no launcher told this process its place (RANK/WORLD_SIZE as torchrun sets, "
                         f"SLURM_ARRAY_TASK_ID/SLURM_ARRAY_TASK_COUNT or SLURM_PROCID/SLURM_NTASKS); pass {name('shard')} I/N")


def _checked(i: int, n: int, what: str) -> Shard:
    if n < 1 or not 0 <= i < n:
        raise ConsensusError(f"{what}: shard {i}/{n} does not exist; I/N needs N >= 1 and 0 <= I < N (0-based: "
                             f"the shards of 4 are 0/4 .. 3/4)")
    return Shard(i, n)


def parse_shard(text: str | None, name: Callable[[str], str] = str) -> Shard | None:
    """None (no sharding), or the Shard that 'I/N' (0-based I) or 'auto' names; an error names the value as
    ``name("shard")`` does (the CLI: its flag)."""
    if text is None or not str(text).strip():
        return None
    t = str(text).strip().lower()
    if t == "auto":
        return _from_env(name)
    flag = name("shard")
    parts = t.split("/")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise ConsensusError(f"{flag} {text!r}: write I/N, shard I (0-based) of N, e.g. {flag} 0/4, or {flag} auto")
    return _checked(int(parts[0]), int(parts[1]), f"{flag} {text}")


def shard_out(path: Path, shard: Shard | None, auto: bool = False, name: Callable[[str], str] = str) -> Path:
    """`path` with ``{shard}`` replaced by the shard's tag; under --shard auto with N > 1 the path must have it.
    An error names `path` and `shard` as ``name`` does (the CLI maps them to --out and --shard)."""
    text = str(path)
    flag = name("path")
    if shard is None:
        if "{shard}" in text:
            raise ConsensusError(f"{flag} {text} has {{shard}} in it but no {name('shard')} was given")
        return path
    if "{shard}" in text:
        return Path(text.replace("{shard}", shard.tag))
    if auto and shard.count > 1:
        raise ConsensusError(f"{name('shard')} auto: every rank would write {flag} {text}; put {{shard}} in it, e.g. "
                             f"{flag} {Path(text).stem}_{{shard}}{Path(text).suffix}")
    return path


def shard_seeds(seed: int, episodes: int, shard: Shard, name: Callable[[str], str] = str) -> tuple[int, int]:
    """(first seed, episodes) of this shard's block of seed .. seed+episodes-1; refuses an empty block (naming
    the shard as ``name("shard")`` does)."""
    lo, hi = shard.block(episodes)
    if hi <= lo:
        raise ConsensusError(f"{name('shard')} {shard}: {episodes} episodes leave shard {shard.index} none; "
                             f"use at most {episodes} shards")
    return seed + lo, hi - lo


def eval_device(spec: str | None = "auto"):
    """The torch.device an evaluation runs its policy on: `spec` resolved on this machine; under torchrun with
    several processes auto and cuda take the process's own GPU (cuda:LOCAL_RANK), as training does."""
    import torch

    from consensus_cli.devices import resolve_device

    if "WORLD_SIZE" in os.environ and "RANK" in os.environ:
        from consensus_cli.training.distributed import rank_device

        return torch.device(rank_device("auto" if spec is None else spec))
    return resolve_device(spec)


def policy_sha256(policy: str | os.PathLike) -> str | None:
    """The content hash of a policy: the manifest with every file it names (their sha256s are in it), or the
    expert file; None for 'scripted'."""
    p = Path(policy)
    if str(policy) == "scripted" or not p.is_file():
        return None
    from consensus_cli.fileio import sha256_file

    return sha256_file(p)


def shard_record(shard: Shard, seed: int, episodes: int, policy, device) -> dict:
    lo, hi = shard.block(episodes)
    return {"index": shard.index, "count": shard.count, "scheme": SCHEME, "all_seeds": [seed, seed + episodes],
            "episodes": episodes, "seeds": [seed + lo, seed + hi], "policy_sha256": policy_sha256(policy),
            "device": str(device)}


def rollout_result(summary, policy: str) -> dict:
    """The dict `consensus rollout --out` writes (and `merge` rebuilds): the summary, then the policy."""
    result = summary.to_dict()
    result["policy"] = str(policy)
    return result


# --- merging --------------------------------------------------------------------------------------
def device_type(d: str) -> str:
    return str(d).split(":")[0]


def check_shards(records: list[tuple[str, dict]], fields: Sequence[str], kind: str) -> list[tuple[str, dict]]:
    """Agreeing shards 0..N-1, each once, in index order; else one line naming the files."""
    if not records:
        raise ConsensusError(f"merge: no {kind} shards given")
    first_name, first = records[0]
    for name, r in records[1:]:
        for f in fields:
            a, b = first["_key"].get(f), r["_key"].get(f)
            if a != b:
                raise ConsensusError(f"merge: {name} and {first_name} are shards of different runs ({f}: {b!r} vs "
                                     f"{a!r}); merge the shards of one run only")
    n = first["shard"]["count"]
    by_index: dict[int, str] = {}
    for name, r in records:
        i = r["shard"]["index"]
        if i in by_index:
            raise ConsensusError(f"merge: shard {i}/{n} is given twice ({by_index[i]} and {name}); give each once")
        by_index[i] = name
    missing = [i for i in range(n) if i not in by_index]
    if missing:
        raise ConsensusError(f"merge: shard{'s' if len(missing) > 1 else ''} "
                             f"{', '.join(f'{i}/{n}' for i in missing)} missing (have {', '.join(f'{i}/{n}' for i in sorted(by_index))}); "
                             "run them, or pass every shard's file")
    return sorted(records, key=lambda nr: nr[1]["shard"]["index"])


def shard_of(obj: dict, name: str, kind: str) -> dict:
    s = obj.get("shard")
    need = ("index", "count", "scheme", "all_seeds", "episodes", "seeds")
    if not isinstance(s, dict) or any(k not in s for k in need):
        article = "an" if kind[0] in "aeiou" else "a"
        raise ConsensusError(f"merge: {name} is not {article} {kind} shard (no 'shard' record): merge the files that "
                             f"`consensus {kind} --shard I/N` runs wrote")
    if s["scheme"] != SCHEME:
        raise ConsensusError(f"merge: {name} was split by {s['scheme']!r}, this version merges {SCHEME!r} shards")
    return s


def merge_rollouts(paths: Sequence[str | os.PathLike]) -> dict:
    """The unsharded rollout result from its shards' files (see the module docstring)."""
    from consensus_cli.evaluation.rollout import EpisodeResult, RolloutSummary
    from consensus_cli.fileio import read_json

    records = []
    for p in paths:
        obj = read_json(p, "rollout shard")
        if "per_episode" not in obj:
            raise ConsensusError(f"merge: {p} is not a rollout result (no per_episode)")
        s = shard_of(obj, str(p), "rollout")
        obj["_key"] = {"count": s["count"], "seed list": s["all_seeds"], "policy": s.get("policy_sha256"),
                       "task": obj.get("task"), "perturbations": obj.get("perturbations"),
                       "time_limit_s": obj.get("time_limit_s"), "device type": device_type(s.get("device", "cpu"))}
        records.append((str(p), obj))
    fields = ("policy", "task", "perturbations", "time_limit_s", "seed list", "count", "device type")
    ordered = check_shards(records, fields, "rollout")
    episodes: list = []
    for name, obj in ordered:
        s = obj["shard"]
        want = list(range(*s["seeds"]))
        got = [int(e["seed"]) for e in obj["per_episode"]]
        lo, hi = (s["all_seeds"][0] + b for b in block_of(s))
        if want != list(range(lo, hi)) or got != want:
            raise ConsensusError(f"merge: {name} holds seeds {got[:1]}..{got[-1:]} ({len(got)}), not its block "
                                 f"{lo}..{hi - 1} of shard {s['index']}/{s['count']}: the file was edited or cut")
        episodes += [EpisodeResult(**e) for e in obj["per_episode"]]
    first = ordered[0][1]
    s0 = first["shard"]
    summary = RolloutSummary(first["task"], episodes, first["time_limit_s"], list(first["perturbations"]),
                             list(range(*s0["all_seeds"])))
    return rollout_result(summary, first["policy"])


def block_of(s: dict) -> tuple[int, int]:
    return Shard(int(s["index"]), int(s["count"])).block(int(s["episodes"]))


def merge_kind(paths: Sequence[str | os.PathLike]) -> str:
    """'rollout' (JSON files) or 'importance' (folders); refuses a mix."""
    kinds = {"importance" if Path(p).is_dir() else "rollout" for p in paths}
    if len(kinds) > 1:
        raise ConsensusError("merge: give rollout shard files (.json) or importance shard folders, not both")
    return kinds.pop() if kinds else "rollout"

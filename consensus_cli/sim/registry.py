"""Task names, aliases and the gymnasium registration of the simulated tasks.

``make_env("occluded-marker", **kwargs)`` (or ``"puzzle-insertion"``, ``"spoon-reorientation"``) builds the env directly (no
gymnasium wrappers, so the env is exactly as deterministic as its seed). ``gymnasium.make("consensus/OccludedMarker-v0")``
works too after ``import consensus_cli``. Keyword arguments override fields of the task's
config (e.g. ``time_limit_s=20``) or of :class:`~consensus_cli.sim.env.SimConfig`.
"""

from __future__ import annotations

import importlib

from consensus_cli.errors import ConsensusError

# canonical task name -> (gymnasium id, env entry point, scripted-expert entry point)
TASKS: dict[str, tuple[str, str, str]] = {
    "occluded_marker": ("consensus/OccludedMarker-v0", "consensus_cli.sim.tasks.occluded_marker:OccludedMarkerEnv",
                        "consensus_cli.sim.scripted:ScriptedExpert"),
    "puzzle_insertion": ("consensus/PuzzleInsertion-v0", "consensus_cli.sim.tasks.puzzle_insertion:PuzzleInsertionEnv",
                         "consensus_cli.sim.tasks.puzzle_insertion:PuzzleExpert"),
    "spoon_reorientation": ("consensus/SpoonReorientation-v0",
                            "consensus_cli.sim.tasks.spoon_reorientation:SpoonReorientationEnv",
                            "consensus_cli.sim.tasks.spoon_reorientation:SpoonExpert"),
}
ALIASES: dict[str, str] = {
    "occluded-marker": "occluded_marker",
    "occludedmarker": "occluded_marker",
    "marker": "occluded_marker",
    "consensus/occludedmarker-v0": "occluded_marker",
    "puzzle-insertion": "puzzle_insertion",
    "puzzleinsertion": "puzzle_insertion",
    "puzzle": "puzzle_insertion",
    "consensus/puzzleinsertion-v0": "puzzle_insertion",
    "spoon-reorientation": "spoon_reorientation",
    "spoonreorientation": "spoon_reorientation",
    "spoon": "spoon_reorientation",
    "consensus/spoonreorientation-v0": "spoon_reorientation",
}


def canonical_task(name: str) -> str:
    """The canonical name of a task given any of its aliases (case-insensitive)."""
    if not isinstance(name, str) or not name.strip():
        raise ConsensusError(f"no task given: use one of {sorted(TASKS)} (aliases: {sorted(ALIASES)})")
    key = name.strip().lower()
    if key in TASKS:
        return key
    if key in ALIASES:
        return ALIASES[key]
    raise ConsensusError(f"unknown task {name!r}: available tasks are {sorted(TASKS)} (aliases: {sorted(ALIASES)})")


def _load(entry: str):
    module, name = entry.split(":")
    return getattr(importlib.import_module(module), name)


def make_env(task_name: str, **kwargs):
    """Construct the env of a task (any alias) with config overrides as keyword arguments."""
    env_cls = _load(TASKS[canonical_task(task_name)][1])
    try:
        return env_cls(**kwargs)
    except TypeError as e:
        raise ConsensusError(f"bad options for task {task_name!r}: {e}") from e


def task_configs(task_name: str, **kwargs):
    """(task config, SimConfig) of the env ``make_env(task_name, **kwargs)`` would build, without building it
    (no physics client): what a planner needs to know the observation shapes."""
    env_cls = _load(TASKS[canonical_task(task_name)][1])
    try:
        return env_cls.configs(**kwargs)
    except TypeError as e:
        raise ConsensusError(f"bad options for task {task_name!r}: {e}") from e


def scripted_expert(task_name: str):
    """A new scripted expert for a task (any alias): ``attach_env(env)``, ``reset()``, ``act(obs)``."""
    return _load(TASKS[canonical_task(task_name)][2])()


# control steps to each task's default time limit (time_limit_s / control_dt_s; a test pins them to the envs):
# gymnasium's TimeLimit wrapper. Give `max_episode_steps=` to gymnasium.make with a longer `time_limit_s=`.
MAX_EPISODE_STEPS: dict[str, int] = {"occluded_marker": 140, "puzzle_insertion": 250, "spoon_reorientation": 200}


def register_all() -> None:
    """Register every task with gymnasium (idempotent). ``import consensus_cli`` arranges this for you."""
    import gymnasium

    for name, (gym_id, entry, _) in TASKS.items():
        if gym_id not in gymnasium.registry:
            gymnasium.register(id=gym_id, entry_point=entry, max_episode_steps=MAX_EPISODE_STEPS[name])

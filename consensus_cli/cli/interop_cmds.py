"""`import lerobot|zarr|robomimic` and `export lerobot`: datasets in other projects' layouts.

Nothing heavy is imported at CLI start: the converters (pyarrow, zarr, av) load inside the commands.
"""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import List, Optional

import typer

from consensus_cli.cli.common import DEFAULT_DATA, flag, flags, force_option, guarded, next_step, out
from consensus_cli.fileio import check_input, check_output

MAP_HELP = ("SRC=OUR: source key -> our key (actions, rewards, dones, robot_state, rgb_<camera>, tactile_<pad>, "
            "features_<name>, pointcloud); join low-dim keys with '+' (a+b=robot_state); ':HxW' reshapes "
            "(v=tactile_left:12x32). Repeat for each key; replaces the format's default for that key.")
VALID_HELP = "Fraction of demos for the validation split when the source has no split of its own."



class PadsAs(str, Enum):
    """How `export lerobot` writes tactile pads."""

    vector = "vector"
    image = "image"


import_app = typer.Typer(help="Convert a dataset from another project's layout into our HDF5 (demos.h5).",
                         no_args_is_help=True)
export_app = typer.Typer(help="Write our HDF5 dataset in another project's layout.", no_args_is_help=True)


def register(app: typer.Typer) -> None:
    app.add_typer(import_app, name="import")
    app.add_typer(export_app, name="export")


def _report(kind: str, src: Path, dst: Path, summary: dict) -> None:
    out.print(f"wrote {dst}: {summary['episodes']} episodes, {summary['frames']} frames from {kind} '{src}' "
              f"(task {summary['task']}, {summary['split']} split)", soft_wrap=True)
    out.print("keys: " + ", ".join(summary["maps"]), soft_wrap=True)
    if summary["left_out"]:
        out.print("left out (no --map names them): " + ", ".join(summary["left_out"]), soft_wrap=True)
    next_step(f"consensus inspect {dst}   (then: consensus train-expert --modality rgb --data {dst})")


def _import(kind: str, fn_name: str, src: Path, dst: Path, maps, task, valid_fraction, seed) -> None:
    import importlib

    mod = importlib.import_module(f"consensus_cli.data.interop.{kind}")
    summary = getattr(mod, fn_name)(src, dst, maps, task=task, valid_fraction=valid_fraction, seed=seed,
                                    name=flags(maps="--map"))
    _report({"lerobot": "LeRobot dataset", "zarr_replay": "replay buffer", "robomimic": "robomimic file"}[kind],
            src, dst, summary)


def _check_fraction(valid_fraction: float) -> None:
    from consensus_cli.errors import ConsensusError

    if not 0.0 <= valid_fraction < 1.0:
        raise ConsensusError(f"--valid-fraction must be in [0, 1), got {valid_fraction}")


@import_app.command("lerobot", help="A LeRobotDataset v3 folder (meta/, data/, videos/) -> demos.h5.")
@guarded
def import_lerobot_cmd(
    src: Path = typer.Argument(..., help="The dataset's root folder (with meta/info.json)."),
    dst: Path = typer.Option(DEFAULT_DATA, "--out", "-o", help="Dataset to write."),
    maps: Optional[List[str]] = typer.Option(None, "--map", help=MAP_HELP),
    task: Optional[str] = typer.Option(None, "--task", help="Task name to record [default: the source's]."),
    valid_fraction: float = typer.Option(0.1, "--valid-fraction", help=VALID_HELP),
    seed: int = typer.Option(0, "--seed", help="Seed of the drawn validation split."),
    force: bool = force_option("the dataset"),
):
    _check_fraction(valid_fraction)
    check_output(dst, force, "--out", what="dataset (.h5)")
    _import("lerobot", "import_lerobot", src, dst, maps, task, valid_fraction, seed)


@import_app.command("zarr", help="A Diffusion Policy replay buffer (.zarr folder or .zarr.zip: data/<key>, "
                    "meta/episode_ends) -> demos.h5.")
@guarded
def import_zarr_cmd(
    src: Path = typer.Argument(..., help="The replay buffer (.zarr folder or .zarr.zip)."),
    dst: Path = typer.Option(DEFAULT_DATA, "--out", "-o", help="Dataset to write."),
    maps: Optional[List[str]] = typer.Option(None, "--map", help=MAP_HELP),
    task: Optional[str] = typer.Option(None, "--task", help="Task name to record [default: the file's name]."),
    valid_fraction: float = typer.Option(0.1, "--valid-fraction", help=VALID_HELP),
    seed: int = typer.Option(0, "--seed", help="Seed of the drawn validation split."),
    force: bool = force_option("the dataset"),
):
    _check_fraction(valid_fraction)
    check_output(dst, force, "--out", what="dataset (.h5)")
    _import("zarr_replay", "import_zarr", src, dst, maps, task, valid_fraction, seed)


@import_app.command("robomimic", help="A robomimic HDF5 file with any key names (data/demo_<i>/obs/<key>) -> demos.h5.")
@guarded
def import_robomimic_cmd(
    src: Path = typer.Argument(..., help="The robomimic .hdf5 file."),
    dst: Path = typer.Option(DEFAULT_DATA, "--out", "-o", help="Dataset to write."),
    maps: Optional[List[str]] = typer.Option(None, "--map", help=MAP_HELP),
    task: Optional[str] = typer.Option(None, "--task", help="Task name to record [default: env_args' env_name]."),
    valid_fraction: float = typer.Option(0.1, "--valid-fraction", help=VALID_HELP),
    seed: int = typer.Option(0, "--seed", help="Seed of the drawn validation split."),
    force: bool = force_option("the dataset"),
):
    _check_fraction(valid_fraction)
    check_output(dst, force, "--out", what="dataset (.h5)")
    _import("robomimic", "import_robomimic", src, dst, maps, task, valid_fraction, seed)


@export_app.command("lerobot", help="demos.h5 -> a LeRobotDataset v3 folder (parquet frames, mp4 videos, meta/).")
@guarded
def export_lerobot_cmd(
    data: Path = typer.Argument(DEFAULT_DATA, help="Our dataset (HDF5)."),
    dst: Path = typer.Option(..., "--out", "-o", help="Folder to create (new or empty)."),
    fps: Optional[float] = typer.Option(None, "--fps", help="Frame rate [default: the data's control rate, else 10]."),
    tactile: PadsAs = typer.Option("vector", "--tactile", help="vector: pads as float (H, W) features, exact; "
                                "image: pads as grey-level videos."),
    lossless: bool = typer.Option(False, "--lossless", help="Lossless H.264 (RGB, crf 0): frames decode exactly, "
                                  "files are larger and browsers do not play them."),
    robot_type: Optional[str] = typer.Option(None, "--robot-type", help="info.json's robot_type."),
):
    from consensus_cli.data.interop.lerobot import export_lerobot

    check_input(data, "DATA", "dataset (.h5)")
    s = export_lerobot(data, dst, fps=fps, tactile=getattr(tactile, "value", tactile), lossless=lossless, robot_type=robot_type,
                       name=flag)
    videos = f", videos {', '.join(s['videos'])} ({s['codec']})" if s["videos"] else ""
    out.print(f"wrote {dst}: LeRobotDataset v3, {s['episodes']} episodes, {s['frames']} frames at {s['fps']} fps"
              f"{videos}", soft_wrap=True)
    next_step(f"LeRobotDataset(repo_id='local/{dst.name}', root='{dst}')   (or: consensus import lerobot {dst})")

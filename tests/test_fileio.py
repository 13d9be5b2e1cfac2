"""Atomic writes: outputs appear whole or not at all, with the permissions the umask gives a new file."""

import os
import stat

import pytest

from consensus_cli.fileio import atomic_path, write_json_atomic


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o002, 0o664), (0o077, 0o600)])
def test_outputs_get_the_umask_permissions_of_a_new_file(tmp_path, umask, mode):
    old = os.umask(umask)
    try:
        write_json_atomic(tmp_path / "policy.json", {"a": 1})
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "policy.json").stat().st_mode) == mode


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "demos.h5"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("killed mid-write")
    assert target.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["demos.h5"]


def test_a_figure_is_written_whole_or_the_old_png_stays(tmp_path):
    import matplotlib.pyplot as plt

    from consensus_cli.fileio import png_figure

    target = tmp_path / "plots" / "success.png"  # the folder does not exist yet
    with png_figure(target, figsize=(2, 2), dpi=50) as (fig, ax):
        ax.plot([0, 1], [0, 1])
    first = target.read_bytes()
    assert first.startswith(b"\x89PNG") and not plt.get_fignums()
    with pytest.raises(ValueError):
        with png_figure(target, figsize=(2, 2), dpi=50) as (fig, ax):
            ax.plot([0, 1], [1, 0])
            raise ValueError("a plotting error half way")
    assert target.read_bytes() == first and not plt.get_fignums()  # closed, and the old plot untouched
    assert sorted(p.name for p in target.parent.iterdir()) == ["success.png"]

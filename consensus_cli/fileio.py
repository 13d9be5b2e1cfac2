"""Atomic file writes and content hashes shared by every writer in the package."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Iterator


def _umask() -> int:
    """The process's umask: read from /proc where Linux offers it (setting it, even back, races other threads)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside `path`; rename it onto `path` only if the block succeeds.

    A crash or an exception leaves whatever was at `path` untouched. The file is flushed to disk (fsync)
    before the rename, and gets the permissions any new file gets under the process's umask (mkstemp's
    0600 would hide datasets and checkpoints from lab-mates).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".tmp-{path.name}.", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        if tmp_path.exists():  # the block may have replaced it (e.g. a writer that renames its own output)
            os.chmod(tmp_path, 0o666 & ~_umask())
            with open(tmp_path, "rb+") as f:
                os.fsync(f.fileno())
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json_atomic(path: str | os.PathLike, obj) -> None:
    write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def read_json(path: str | os.PathLike, what: str = "JSON file") -> dict:
    """A JSON object from ``path``, or a ConsensusError naming the file and what is wrong with it."""
    from consensus_cli.errors import ConsensusError

    path = check_input(path, what, "JSON file")  # a folder, a link loop, unreadable: said as such
    try:
        obj = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConsensusError(f"{what} '{path}' does not exist") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConsensusError(f"{what} '{path}' cannot be read as JSON ({e}); give the file that was written for it") from None
    if not isinstance(obj, dict):
        raise ConsensusError(f"{what} '{path}' holds a JSON {type(obj).__name__}, not an object")
    return obj


# --- what a command checks before it reads or writes a user's path ------------------------------
def _nearest_existing(path: Path) -> Path:
    p = path
    while not os.path.lexists(p) and p != p.parent:
        p = p.parent
    return p


def check_input(path: str | os.PathLike, flag: str, what: str = "file", *, folder: bool = False) -> Path:
    """`path` as a readable input `what` (a file; a folder with ``folder=True``), or a one-line ConsensusError
    naming `flag`, the path and what is wrong: does not exist, a broken link, a symlink loop, a folder where
    a file belongs (or the reverse), not readable."""
    import errno
    import stat

    from consensus_cli.errors import ConsensusError

    path = Path(path)
    head = f"{flag} '{path}'"
    try:
        st = os.stat(path)
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise ConsensusError(f"{head} is a symbolic link loop (it points back at itself): give the real "
                                 f"{what}") from None
        if e.errno in (errno.ENOENT, errno.ENOTDIR):
            if os.path.islink(path):
                raise ConsensusError(f"{head} is a broken symbolic link (to '{os.readlink(path)}'): give an "
                                     f"existing {what}") from None
            raise ConsensusError(f"{head} does not exist: give an existing {what}") from None
        if e.errno == errno.EACCES:
            raise ConsensusError(f"{head} cannot be reached (permission denied on a folder above it)") from None
        raise ConsensusError(f"{head} cannot be read ({e.strerror})") from None
    if folder and not stat.S_ISDIR(st.st_mode):
        raise ConsensusError(f"{head} is a file, not a folder: give the {what}")
    if not folder and stat.S_ISDIR(st.st_mode):
        raise ConsensusError(f"{head} is a folder, not a file: give the {what} inside it")
    if not os.access(path, os.R_OK | (os.X_OK if folder else 0)):
        raise ConsensusError(f"{head} is not readable by this user (permissions {stat.filemode(st.st_mode)}): "
                             f"fix its permissions or copy it")
    return path


def check_output(path: str | os.PathLike, force: bool, flag: str = "--out", *, what: str = "file",
                 folder: bool = False, replace_hint: str = "--force", exists_ok: bool = False) -> Path:
    """That `path` can take a new output (a file; a folder with ``folder=True``) before any work is done,
    or a one-line ConsensusError naming `flag`: it already exists (unless `force`; `replace_hint` names the
    option that replaces it; `exists_ok` for a folder that may hold other things), it is a folder where a
    file goes (or the reverse), a path component is a file, a symlink loop, or the place is not writable.
    Creates nothing: the writers make missing folders (fileio.atomic_path)."""
    import errno
    import stat

    from consensus_cli.errors import ConsensusError

    path = Path(path)
    head = f"{flag} '{path}'"
    try:
        st = os.stat(path)
    except OSError as e:
        st = None
        if e.errno == errno.ELOOP:
            raise ConsensusError(f"{head} is a symbolic link loop: give another {flag}") from None
        if e.errno == errno.ENOTDIR:
            raise ConsensusError(f"{head}: '{_first_file_in(path)}' is a file, so no folder can be made "
                                 f"there; give another {flag}") from None
        if e.errno not in (errno.ENOENT,):
            raise ConsensusError(f"{head} cannot be used ({e.strerror}); give another {flag}") from None
    if st is not None:
        is_dir = stat.S_ISDIR(st.st_mode)
        if is_dir and not folder:
            raise ConsensusError(f"{head} is a folder: give a file name for the {what} (e.g. '{path / 'NAME'}')")
        if folder and not is_dir:
            raise ConsensusError(f"{head} is a file, not a folder: give a folder for the {what}")
        if not force and not exists_ok:
            raise ConsensusError(f"{head} already exists: pass {replace_hint} to replace it, or give another {flag}")
        where = path if folder else path.parent
        if not os.access(where, os.W_OK | os.X_OK):
            raise ConsensusError(f"{head}: cannot write in '{where}' (permission denied); give another {flag}")
        return path
    if os.path.islink(path):
        raise ConsensusError(f"{head} is a broken symbolic link (to '{os.readlink(path)}'): remove it or give "
                             f"another {flag}")
    anchor = _nearest_existing(path.parent if str(path.parent) else Path("."))
    if not anchor.is_dir():
        raise ConsensusError(f"{head}: '{anchor}' is a file, so no folder can be made there; give another {flag}")
    if not os.access(anchor, os.W_OK | os.X_OK):
        made = "" if anchor == path.parent else f" (to make '{path.parent}')"
        raise ConsensusError(f"{head}: cannot write in '{anchor}'{made}: permission denied; give another {flag}")
    return path


def _first_file_in(path: Path) -> Path:
    """The first component of `path` that exists and is not a folder."""
    for p in reversed(path.parents):
        if os.path.lexists(p) and not p.is_dir():
            return p
    return path


@contextlib.contextmanager
def png_figure(path: str | os.PathLike, *args, save_dpi: float | None = None, **kwargs):
    """``plt.subplots(*args, **kwargs)`` on the Agg backend, yielding (figure, axes); when the block ends the
    figure is laid out and written to ``path`` as a PNG atomically; it is closed either way."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(*args, **kwargs)
    try:
        yield fig, axes
        fig.tight_layout()
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png", **({} if save_dpi is None else {"dpi": save_dpi}))
    finally:
        plt.close(fig)

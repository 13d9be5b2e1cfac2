"""Import and export of datasets in other projects' layouts, one module per format.

- ``lerobot``:    LeRobotDataset v3 folders (parquet frames, mp4 videos, meta/ JSON and parquet), both ways
- ``zarr_replay``: Diffusion Policy replay buffers (zarr ``data/<key>`` over all episodes, ``meta/episode_ends``)
- ``robomimic``:  robomimic HDF5 files from elsewhere (any key names)
- ``mapping``:    ``--map SRC=OUR`` specs that turn source keys into this package's canonical keys
- ``video``:      the one mp4 writer and reader (H.264 by default), shared with ``rollout --video``

zarr, pyarrow and av are the ``interop`` extra; each is imported where it is used (``require``), so that
``import consensus_cli`` and the CLI start without them.
"""

from __future__ import annotations

import importlib

from consensus_cli.errors import ConsensusError

INSTALL_HINT = "pip install 'consensus_cli[interop]'"


def require(module: str, what: str):
    """Import an optional dependency of the interop extra, or say in one line how to install it."""
    try:
        return importlib.import_module(module)
    except ImportError:
        top = module.split(".")[0]
        raise ConsensusError(f"{what} needs the Python package '{top}', which is not installed: "
                             f"run `{INSTALL_HINT}`") from None

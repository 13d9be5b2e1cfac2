"""The by-hand sequence on a small case gives exactly the bytes it gave before the redesign.

collect (one marker episode, seed 0) -> train-expert tactile and rgb (tiny, 3 steps) -> compose 0.5/0.5, each as
a user runs it (a fresh process, one thread). The SHA-256 of every output is pinned: a refactoring that changes
a dataset, an expert or a manifest by one bit fails here. A change that means to change the outputs updates the
hashes here and says why in its commit. History of the pin (2026-12-24):
- first pinned: the experts and the manifest were the bytes that commit 72500ab (before the composition, the
  loaders and the experiments were redesigned) writes from the same dataset; the dataset differed from that
  commit's only by the robomimic `env_args["type"]` added for issue 33;
- then the view rule (a K = 1 expert reads the full-resolution pad, issue 31): tac.st has other weights (its
  encoder sees the 12x32 pad, not the 3x8 pooling), rgb.st the same tensors and one more config field
  (view_rule), so the manifest's hashes changed too; demos.h5 unchanged;
- then images deflated instead of LZF-compressed (LZF's output varied from write to write, so same-seed
  collections differed by bytes): demos.h5 has other bytes and the same contents; the experts the same
  tensors, only the dataset's SHA-256 in their provenance changed, and so the manifest's hashes.

Floating-point results depend on the torch build and the CPU's kernels, so the pin holds where it was taken
(torch 2.13.0, CPU capability AVX512); elsewhere the test still asserts that two runs give the same bytes.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

PINNED_ON = ("2.13.0+cpu", "AVX512")
PINNED = {
    "demos.h5": "707a9810943cbfbc5856903d3b386a526a03a8b74d703d556e4e76899e9e5e0f",
    "tac.st": "2b6a3d31e517e55459490a09f56f347864281026887c5845a556ba868e1dac4a",
    "rgb.st": "8bf99e4842dae3c13d30fb00a7db1af688c1d4af3acf7ae54846bfd2ce492986",
    "policy.json": "0025ebccd39ddfd7f2e38340e1701cb377350b020bad58c04ffc64d4f729516e",
}
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
COMMANDS = [
    ["collect", "--task", "occluded-marker", "-n", "1", "--seed", "0", "-o", "demos.h5"],
    ["train-expert", "-m", "tactile", "--data", "demos.h5", "-o", "tac.st", "--size", "tiny", "-K", "1",
     "--steps", "3", "--batch-size", "4", "--quiet"],
    ["train-expert", "-m", "rgb", "--data", "demos.h5", "-o", "rgb.st", "--size", "tiny", "-K", "1",
     "--steps", "3", "--batch-size", "4", "--quiet"],
    ["compose", "rgb.st", "tac.st", "--weights", "0.5,0.5", "-o", "policy.json"],
]


def _sequence(folder: Path) -> dict[str, str]:
    folder.mkdir()
    for cmd in COMMANDS:
        res = subprocess.run([sys.executable, "-m", "consensus_cli", *cmd], cwd=folder, env=ENV,
                             capture_output=True, text=True, timeout=300)
        assert res.returncode == 0, (cmd, res.stdout[-1000:], res.stderr[-2000:])
    return {name: hashlib.sha256((folder / name).read_bytes()).hexdigest() for name in PINNED}


def test_the_by_hand_sequence_writes_the_pinned_bytes(tmp_path):
    first = _sequence(tmp_path / "a")
    here = (torch.__version__, torch.backends.cpu.get_cpu_capability())
    if here == PINNED_ON:
        assert first == PINNED, "outputs changed: if that is intended, update PINNED and say why in the commit"
    else:
        assert _sequence(tmp_path / "b") == first, "the same seeds must give the same bytes"
        pytest.skip(f"hashes pinned on torch {PINNED_ON[0]} / {PINNED_ON[1]}, this is {here[0]} / {here[1]}: "
                    "checked run-to-run identity only")

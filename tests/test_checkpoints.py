"""The shipped checkpoints (checkpoints/occluded_marker/): every manifest loads, which checks the SHA-256 of
every expert and router file it names, and the folder stays within the size the repository can carry."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from consensus_cli.policy.checkpoint import EXPERT_KIND, read_meta

SHIPPED = Path(__file__).resolve().parents[1] / "checkpoints" / "occluded_marker"
MANIFESTS = sorted(SHIPPED.glob("*.json"))


def test_the_shipped_folder_is_small_and_lists_its_methods():
    assert MANIFESTS, "checkpoints/occluded_marker/ holds no manifest"
    total = sum(p.stat().st_size for p in SHIPPED.iterdir() if p.is_file())
    assert total <= 40e6, f"{total / 1e6:.1f} MB"
    readme = (SHIPPED / "README.md").read_text()
    for m in MANIFESTS:
        assert m.name in readme  # every method has its row and its command


@pytest.mark.parametrize("manifest", MANIFESTS, ids=[m.stem for m in MANIFESTS])
def test_each_shipped_policy_loads_with_its_hashes(manifest):
    from consensus_cli.policy.composed import load_policy

    policy = load_policy(manifest)  # refuses a file whose SHA-256 is not the manifest's
    assert policy.experts
    for e in json.loads(manifest.read_text())["experts"]:
        meta = read_meta(SHIPPED / e["path"], EXPERT_KIND, "expert file")
        assert meta["provenance"]["storage"] == "fp16" and len(meta["provenance"]["packed_from"]) == 64

"""Property tests: valid expert files, router files, manifests and recipes mutated field by field (a key
deleted, a value replaced by another type, a huge, negative or non-finite number, a string, null, nested
lists, an unknown key, an entry repeated), and expert files as bytes (truncated, a byte changed, a header
length overwritten). Loading either succeeds or raises one ConsensusError, never another exception, and
never takes long. The valid files are built once per module; every test runs a bounded, derandomized
number of examples (EXAMPLES each)."""

import copy
import json
import os
import struct
import time
import tomllib
import warnings
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import rewrite_meta, write_tiny_experts

import consensus_cli
from consensus_cli.errors import ConsensusError
from consensus_cli.schema import UnknownFieldWarning

# CONSENSUS_FUZZ_EXAMPLES=2000 runs that many random (not derandomized) examples per test, to hunt for more
EXAMPLES = int(os.environ.get("CONSENSUS_FUZZ_EXAMPLES", "0")) or 40
SLOW_S = 30.0  # one load taking this long would be a hang (allocation or loop driven by a field)
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize="CONSENSUS_FUZZ_EXAMPLES" not in os.environ,
                database=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

NASTY = st.one_of(
    st.sampled_from([None, True, False, "", "abc", "eight", -1, 0, 1, 2, 3, 7, 2 ** 31, 2 ** 63, 10 ** 12, -10 ** 12,
                     1e308, -1e308, float("nan"), float("inf"), float("-inf"), 0.5, -0.5, 1e-300, [], {}, [[1]],
                     [1, 2], ["a"], {"a": 1}, [None], "x" * 5000, [0] * 3000, [200000, 200000], "../../etc/passwd",
                     "a\x00b", "é" * 10]),
    st.integers(-2 ** 70, 2 ** 70), st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=20),
)


def node_paths(obj, prefix=()):
    """Every path (a tuple of keys and indices) to a node of a JSON-like object, the root included."""
    out = [prefix]
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += node_paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj[:4]):
            out += node_paths(v, prefix + (i,))
    return out


@st.composite
def mutated(draw, valid):
    """``valid`` with one node changed: deleted, replaced, a key added, or (lists) an entry repeated."""
    obj = copy.deepcopy(valid)
    paths = [p for p in node_paths(obj) if p]
    path = draw(st.sampled_from(paths))
    parent = obj
    for key in path[:-1]:
        parent = parent[key]
    last = path[-1]
    op = draw(st.sampled_from(["replace", "replace", "replace", "delete", "add_key", "repeat", "nest"]))
    if op == "delete":
        del parent[last]
    elif op == "add_key" and isinstance(parent[last], dict):
        parent[last][draw(st.sampled_from(["extra", "kind", "path", "sha256", "format_version"]))] = draw(NASTY)
    elif op == "repeat" and isinstance(parent[last], list) and parent[last]:
        parent[last] = parent[last][:1] * draw(st.sampled_from([2, 17, 1000, 100_000]))
    elif op == "nest":
        parent[last] = [parent[last]]
    else:
        parent[last] = draw(NASTY)
    return obj


def clean_or_consensus_error(fn, *args):
    """fn(*args) returns, or raises ConsensusError; anything else (or taking SLOW_S) fails the property."""
    t = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UnknownFieldWarning)
        try:
            fn(*args)
        except ConsensusError as e:
            assert str(e) and "\n" not in str(e), repr(e)
    assert time.perf_counter() - t < SLOW_S, f"{fn.__name__} took {time.perf_counter() - t:.1f} s"


@pytest.fixture(scope="module")
def valid(tmp_path_factory):
    from consensus_cli.policy.manifest import write_manifest
    from consensus_cli.policy.router import Router, save_router
    from safetensors import safe_open

    d = tmp_path_factory.mktemp("fuzz")
    experts = write_tiny_experts(d)
    write_manifest(d / "policy.json", experts, weights=[0.5, 0.5])
    save_router(d / "r.router.st", Router([e.expert.embedding_dim for e in experts], [1, 1], hidden=8), experts)
    write_manifest(d / "routed.json", experts, router_path=d / "r.router.st", router_variant="modality")

    def meta(p):
        with safe_open(str(p), framework="pt") as f:
            return json.loads(f.metadata()["consensus"])

    recipe = Path(consensus_cli.__path__[0]) / "recipes" / "mini.toml"
    return {"dir": d, "expert_meta": meta(d / "a.st"), "router_meta": meta(d / "r.router.st"),
            "manifest": json.loads((d / "policy.json").read_text()),
            "routed": json.loads((d / "routed.json").read_text()),
            "expert_bytes": (d / "a.st").read_bytes(), "recipe": tomllib.loads(recipe.read_text())}


@FUZZ
@given(data=st.data())
def test_mutated_expert_metadata_loads_or_is_one_consensus_error(valid, data):
    from consensus_cli.inspect import inspect_path
    from consensus_cli.policy.expert_file import load_expert

    meta = data.draw(mutated(valid["expert_meta"]))
    p = rewrite_meta(valid["dir"] / "a.st", valid["dir"] / "fuzz.st", lambda m: (m.clear(), m.update(meta)))
    clean_or_consensus_error(load_expert, p)
    clean_or_consensus_error(inspect_path, p)


@FUZZ
@given(data=st.data())
def test_damaged_expert_bytes_load_or_are_one_consensus_error(valid, data):
    from consensus_cli.inspect import inspect_path
    from consensus_cli.policy.checkpoint import file_kind
    from consensus_cli.policy.expert_file import load_expert

    raw = bytearray(valid["expert_bytes"])
    (header_len,) = struct.unpack("<Q", raw[:8])
    op = data.draw(st.sampled_from(["truncate", "flip", "header_len", "header_byte"]))
    if op == "truncate":
        raw = raw[:data.draw(st.integers(0, len(raw) - 1))]
    elif op == "flip":
        i = data.draw(st.integers(0, len(raw) - 1))
        raw[i] ^= data.draw(st.integers(1, 255))
    elif op == "header_len":
        raw[:8] = struct.pack("<Q", data.draw(st.sampled_from([0, 1, 7, header_len - 1, header_len + 1, 2 ** 40, 2 ** 64 - 1])))
    else:  # a byte of the JSON header (the tensor table and the metadata)
        i = data.draw(st.integers(8, 8 + header_len - 1))
        raw[i] = data.draw(st.sampled_from(list(b'{}[]",:0123456789-.eE \\x')))
    p = valid["dir"] / "bytes.st"
    p.write_bytes(bytes(raw))
    file_kind(p)  # never raises
    clean_or_consensus_error(load_expert, p)
    clean_or_consensus_error(inspect_path, p)


@FUZZ
@given(data=st.data())
def test_mutated_router_metadata_loads_or_is_one_consensus_error(valid, data):
    from consensus_cli.inspect import inspect_path
    from consensus_cli.policy.expert_file import load_expert
    from consensus_cli.policy.router import load_router

    meta = data.draw(mutated(valid["router_meta"]))
    p = rewrite_meta(valid["dir"] / "r.router.st", valid["dir"] / "fuzz.router.st", lambda m: (m.clear(), m.update(meta)))
    if "loaded" not in valid:
        valid["loaded"] = [load_expert(valid["dir"] / n) for n in ("a.st", "b.st")]
    experts = valid["loaded"]
    clean_or_consensus_error(load_router, p, experts)
    clean_or_consensus_error(inspect_path, p)


@FUZZ
@given(data=st.data(), which=st.sampled_from(["manifest", "routed"]))
def test_mutated_manifest_loads_or_is_one_consensus_error(valid, data, which):
    from consensus_cli.inspect import inspect_path
    from consensus_cli.policy.composed import load_policy

    m = data.draw(mutated(valid[which]))
    p = valid["dir"] / "fuzz.json"
    p.write_text(json.dumps(m))
    clean_or_consensus_error(inspect_path, p)
    clean_or_consensus_error(load_policy, p)


@FUZZ
@given(data=st.data())
def test_mutated_recipe_parses_or_is_one_consensus_error(valid, data):
    from consensus_cli.experiments.recipe import parse_recipe

    doc = data.draw(mutated(valid["recipe"]))
    clean_or_consensus_error(parse_recipe, doc)

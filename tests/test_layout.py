"""The layout is the architecture: imports point down the layers (data, networks, diffusion -> policy ->
training, sim, evaluation -> experiments -> cli), with no import circle, counting imports inside functions."""

import ast
from pathlib import Path

import consensus_cli

ROOT = Path(consensus_cli.__file__).parent
# a package may import the packages of its own layer and the layers below; sim stands beside the policy
LAYER = {"errors": 0, "fileio": 0, "data": 1, "networks": 1, "diffusion": 1, "devices": 1, "schema": 0, "procs": 0, "sim": 2, "policy": 2,
         "training": 3, "evaluation": 3, "inspect": 3, "experiments": 4, "cli": 5, "__main__": 6}


def _modules() -> dict[str, Path]:
    out = {}
    for p in ROOT.rglob("*.py"):
        parts = ("consensus_cli",) + p.relative_to(ROOT).with_suffix("").parts
        out[".".join(parts).removesuffix(".__init__")] = p
    return out


def _imports() -> dict[str, set[str]]:
    mods = _modules()
    edges: dict[str, set[str]] = {m: set() for m in mods}
    for m, p in mods.items():
        for node in ast.walk(ast.parse(p.read_text())):
            names = []
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("consensus_cli"):
                names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            edges[m] |= {n for n in names if n in mods and n != m}
    return edges


def _circles(edges: dict[str, set[str]]) -> list[set[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(comp)

    for v in edges:
        if v not in index:
            visit(v)
    return out


def _layer(module: str) -> int:
    parts = module.split(".")
    return 0 if len(parts) == 1 else LAYER[parts[1]]  # the package root holds the version and the error type


def test_no_import_circle():
    assert _circles(_imports()) == []


def test_imports_point_down_the_layers():
    upward = [(m, t) for m, ts in _imports().items() for t in ts
              if _layer(t) > _layer(m) and not m.endswith(".__init__") and m != "consensus_cli"]
    assert not upward, upward


def test_the_composition_has_one_home():
    """Sampling and the composed training loss both call policy/composition.py; neither writes its own sum."""
    edges = _imports()
    for user in ("consensus_cli.policy.composed", "consensus_cli.training.train_composed"):
        assert "consensus_cli.policy.composition" in edges[user], user
    for path in (ROOT / "policy" / "composed.py", ROOT / "training" / "train_composed.py"):
        assert "einsum" not in path.read_text(), path  # the weighted sum is composition.composed_noise


def test_the_cli_starts_without_torch():
    """`consensus --help` / `--version` build the whole command tree without importing torch (well under a second)."""
    import subprocess
    import sys

    code = "import sys, consensus_cli.cli.app; print('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == "False"

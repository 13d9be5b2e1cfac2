"""consensus: modality-specific diffusion experts composed by consensus weights.

Each sensing modality (RGB, tactile, point cloud, pre-computed features; robot state joins every one)
gets its own diffusion-policy expert with K sub-policies. At every denoising step the composed policy
sums the experts' predicted noise, weighted by consensus weights from a router or set by hand:

    eps(a^k, s, k) = sum_i w_i(s) * (1/K_i) * sum_j eps_ij(a^k, m_i, k)
"""

__version__ = "0.1.0"

from consensus_cli.errors import ConsensusError  # noqa: E402

# The library's front door, imported on first use so that `import consensus_cli` (and the CLI's --help)
# stays light: name -> module that defines it.
# train_expert -> one .st file; compose -> a manifest binding .st files with manual or learned weights;
# load_policy -> a ComposedPolicy (act / predict_chunk); rollout -> a simulated evaluation's summary.
_API = {"train_expert": "consensus_cli.training.train_expert", "TrainConfig": "consensus_cli.training.trainer",
        "compose": "consensus_cli.training.compose", "load_policy": "consensus_cli.policy.composed",
        "ComposedPolicy": "consensus_cli.policy.composed", "rollout": "consensus_cli.evaluation.rollout",
        "make_env": "consensus_cli.sim"}

__all__ = ["ConsensusError", "__version__", *_API]


def _register_with_gymnasium() -> None:
    """Make ``gymnasium.make("consensus/OccludedMarker-v0")`` work after ``import consensus_cli``.

    Gymnasium 1.x dropped plugin entry points, and importing it here would slow every CLI start, so the tasks
    are registered now if gymnasium is already imported, else right after it is (a one-shot import hook).
    """
    import sys

    def register() -> None:
        from consensus_cli.sim.registry import register_all

        register_all()

    if "gymnasium" in sys.modules:
        register()
        return

    import importlib.abc
    import importlib.util

    class _AfterGymnasium(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name != "gymnasium":
                return None
            sys.meta_path.remove(self)
            spec = importlib.util.find_spec(name)
            if spec is None or spec.loader is None or not hasattr(spec.loader, "exec_module"):
                return spec
            exec_module = spec.loader.exec_module

            def exec_then_register(module):
                exec_module(module)
                register()

            spec.loader.exec_module = exec_then_register
            return spec

    if not any(type(f).__name__ == "_AfterGymnasium" for f in sys.meta_path):
        sys.meta_path.insert(0, _AfterGymnasium())


_register_with_gymnasium()


def __getattr__(name: str):
    if name in _API:
        import importlib

        return getattr(importlib.import_module(_API[name]), name)
    raise AttributeError(f"module 'consensus_cli' has no attribute {name!r}")

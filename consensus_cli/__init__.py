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
_API = {"load_policy": "consensus_cli.policy.composed", "ComposedPolicy": "consensus_cli.policy.composed"}

__all__ = ["ConsensusError", "__version__", *_API]


def __getattr__(name: str):
    if name in _API:
        import importlib

        return getattr(importlib.import_module(_API[name]), name)
    raise AttributeError(f"module 'consensus_cli' has no attribute {name!r}")

"""consensus: modality-specific diffusion experts composed by consensus weights.

Each sensing modality (RGB, tactile, point cloud, pre-computed features; robot state joins every one)
gets its own diffusion-policy expert with K sub-policies. At every denoising step the composed policy
sums the experts' predicted noise, weighted by consensus weights from a router or set by hand:

    eps(a^k, s, k) = sum_i w_i(s) * (1/K_i) * sum_j eps_ij(a^k, m_i, k)
"""

__version__ = "0.1.0"

from consensus_cli.errors import ConsensusError  # noqa: E402

__all__ = ["ConsensusError", "__version__"]

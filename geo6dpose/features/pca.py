"""Per-object PCA of patch descriptors (paper Sec. 3.3, Eq. 2).

Fitted on all foreground template descriptors of one object; applied to template and scene
descriptors alike. The fit is deterministic: an eigendecomposition of the covariance (no
randomised SVD), eigenvector signs fixed so the largest-magnitude entry is positive, and a
seeded subsample when there are more descriptors than ``max_samples``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

#: Rows per chunk of the Gram accumulation and the projection: the float32 copy of a chunk
#: (8192 x 768 x 4 B = 25 MB) replaces a full-size one (120k templates rows: 370 MB).
_CHUNK_ROWS = 8192


@dataclass(frozen=True)
class PCAProjection:
    """``x -> normalize((x - mean) @ components)``; identity-like when ``components`` is None.

    Attributes:
        mean: (D,) float32.
        components: (D x D_pca) float32, columns sorted by decreasing variance; None = no PCA.
        explained_variance: (D_pca,) variances of the kept components (for the book's plots).
        total_variance: sum of all D variances.
    """

    mean: np.ndarray
    components: np.ndarray | None
    explained_variance: np.ndarray
    total_variance: float
    _tensors: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    @property
    def out_dim(self) -> int:
        return len(self.mean) if self.components is None else self.components.shape[1]

    def tensors(self, device: torch.device | str, dtype: torch.dtype = torch.float32):
        """(mean (D,), components (D x D_pca) or None) as tensors, made once per device and dtype
        (inference projects every instance: no host-to-device copy per call)."""
        key = (str(torch.device(device)), dtype)
        if key not in self._tensors:
            comp = None if self.components is None else torch.as_tensor(self.components, device=device, dtype=dtype)
            self._tensors[key] = (torch.as_tensor(self.mean, device=device, dtype=dtype), comp)
        return self._tensors[key]

    def project(self, x: torch.Tensor) -> torch.Tensor:
        """Descriptors ``x (...xD)`` -> unit-norm ``(...xD_pca)`` (cosine similarity = dot product).

        Computed in ``x``'s dtype (float16 input: in float32, chunk by chunk).
        """
        if x.dtype in (torch.float16, torch.bfloat16):
            flat = x.reshape(-1, x.shape[-1])
            out = torch.empty((flat.shape[0], self.out_dim), dtype=torch.float32, device=x.device)
            for a in range(0, flat.shape[0], _CHUNK_ROWS):
                out[a:a + _CHUNK_ROWS] = self.project(flat[a:a + _CHUNK_ROWS].float())
            return out.reshape(*x.shape[:-1], self.out_dim)
        mean, comp = self.tensors(x.device, x.dtype)
        y = x - mean
        if comp is not None:
            y = y @ comp
        return torch.nn.functional.normalize(y, dim=-1)


def fit_pca(x: np.ndarray, dim: int | None, seed: int = 0, max_samples: int = 200_000) -> PCAProjection:
    """Fit a PCA on descriptors ``x (NxD)``; ``dim=None`` keeps all D (centring only).

    ``dim`` larger than D is clipped to D.
    """
    x = np.asarray(x)
    if x.dtype not in (np.float16, np.float32):
        x = x.astype(np.float32)
    if len(x) > max_samples:
        x = x[np.random.default_rng(seed).choice(len(x), max_samples, replace=False)]
    xt = torch.from_numpy(np.ascontiguousarray(x))
    mean = np.zeros(x.shape[1]) if len(x) == 0 else \
        sum(c.double().sum(0) for c in xt.split(_CHUNK_ROWS)).numpy() / len(x)
    # Gram matrix in float32 chunks (the N x D x D product is the cost: ~10x faster than float64)
    # summed in float64; eigh in float64 through torch (MKL: ~3x numpy's on 768 x 768)
    m32 = torch.from_numpy(mean.astype(np.float32))
    cov = torch.zeros((x.shape[1], x.shape[1]), dtype=torch.float64)
    for c in xt.split(_CHUNK_ROWS):
        c = c.float() - m32
        cov += (c.T @ c).double()
    evals, evecs = (a.numpy() for a in torch.linalg.eigh(cov / max(len(x) - 1, 1)))
    order = np.argsort(evals)[::-1]
    evals, evecs = np.clip(evals[order], 0, None), evecs[:, order]
    flip = np.sign(evecs[np.abs(evecs).argmax(0), np.arange(evecs.shape[1])])
    evecs = evecs * np.where(flip == 0, 1, flip)
    if dim is None:
        return PCAProjection(mean.astype(np.float32), None, evals.astype(np.float32), float(evals.sum()))
    k = min(dim, x.shape[1])
    return PCAProjection(mean.astype(np.float32), evecs[:, :k].astype(np.float32),
                         evals[:k].astype(np.float32), float(evals.sum()))

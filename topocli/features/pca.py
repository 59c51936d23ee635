"""PCA projection of features (§III-C2 of Felicioni et al., "Vision-based Topological Localization
for MAVs": MLF reduced to 512 dimensions, fitted only on the node features of training graphs),
stored as plain arrays so that a backend saves it inside its safetensors checkpoint."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from topocli.core.errors import InputError


def unit_rows(x: np.ndarray) -> np.ndarray:
    """Each row scaled to unit L2 norm (float32; all-zero rows stay zero)."""
    x = np.asarray(x, dtype=np.float32)
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


@dataclass
class PCAProjection:
    mean: np.ndarray  # (D,)
    components: np.ndarray  # (k, D), rows orthonormal
    explained_variance_ratio: np.ndarray  # (k,)

    @classmethod
    def fit(cls, x: np.ndarray, dim: int = 512, seed: int = 0) -> PCAProjection:
        """Fit on N × D features (scikit-learn's randomized SVD when it pays, exact otherwise)."""
        from sklearn.decomposition import PCA

        x = np.asarray(x, dtype=np.float32)
        n, d = x.shape
        if d < dim:
            raise InputError(
                f"PCA to {dim} dimensions: the features have only {d}",
                hint=f"ask for at most {d} (--param BACKEND.feature_dim or BACKEND.pca_dim)",
            )
        if n < dim:
            raise InputError(
                f"PCA to {dim} dimensions needs at least {dim} training samples, got {n}",
                hint="use more training graphs, or fewer dimensions (--param BACKEND.feature_dim"
                " or BACKEND.pca_dim)",
            )
        solver = "randomized" if min(n, d) > 2 * dim else "full"
        pca = PCA(n_components=dim, svd_solver=solver, random_state=seed).fit(x)
        return cls(
            pca.mean_.astype(np.float32),
            pca.components_.astype(np.float32),
            pca.explained_variance_ratio_.astype(np.float32),
        )

    def transform(self, x: np.ndarray) -> np.ndarray:
        """N × D → N × k. The product runs in torch, on the same threads as the networks: numpy's
        BLAS threads keep spinning after a call and slowed the next GRNN step 2.3× on 2 cores."""
        import torch

        x = torch.from_numpy(np.asarray(x, dtype=np.float32))
        with torch.inference_mode():
            out = (x - torch.from_numpy(self.mean)) @ torch.from_numpy(self.components).T
        return out.numpy()

    def state_dict(self, prefix: str = "pca.") -> dict[str, np.ndarray]:
        return {
            f"{prefix}mean": self.mean,
            f"{prefix}components": self.components,
            f"{prefix}explained_variance_ratio": self.explained_variance_ratio,
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, np.ndarray], prefix: str = "pca.") -> PCAProjection:
        return cls(
            state[f"{prefix}mean"],
            state[f"{prefix}components"],
            state[f"{prefix}explained_variance_ratio"],
        )

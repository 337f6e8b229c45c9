"""PCA-whitening of VLAD vectors, as in Torii et al.'s 247code (and Jegou & Chum 2012)."""

from __future__ import annotations

import json
import logging
import os
import zipfile
from pathlib import Path

import numpy as np

from nightday.errors import PCAError, ShapeError

__all__ = ["PCAWhitening"]

logger = logging.getLogger(__name__)


#: The ``format`` field of the files :meth:`PCAWhitening.save` writes.
_FORMAT = "nightday.PCAWhitening/1"


class PCAWhitening:
    """Project onto the top principal directions, divide by their standard deviations, L2.

    ``fit`` estimates the covariance of the (mean-centred) training vectors, e.g.
    the reference database's VLADs. 247code projects *without* subtracting the mean
    (``center=False``, the default); ``center=True`` subtracts it.

    Args:
        dim: output dimension; capped at ``min(input dim, n_samples - 1)`` when fitting.
        center: subtract the training mean before projecting.
        eps: added to the eigenvalues before whitening.

    Example:
        >>> import numpy as np
        >>> x = np.random.default_rng(0).standard_normal((50, 20)).astype(np.float32)
        >>> pca = PCAWhitening(dim=8).fit(x)
        >>> pca.transform(x).shape
        (50, 8)
    """

    def __init__(self, dim: int = 4096, center: bool = False, eps: float = 1e-9) -> None:
        if dim < 1:
            raise PCAError(f"PCA dimension must be positive, got {dim}")
        self.dim = int(dim)
        self.center = bool(center)
        self.eps = float(eps)
        self.mean: np.ndarray | None = None
        self.components: np.ndarray | None = None  # (dim, input_dim), rows scaled by 1/sqrt(lambda)
        self.eigenvalues: np.ndarray | None = None

    @property
    def fitted(self) -> bool:
        """Whether :meth:`fit` or :meth:`load` has set the projection.

        Example:
            >>> import numpy as np
            >>> pca = PCAWhitening(dim=4)
            >>> pca.fitted, pca.fit(np.random.default_rng(0).standard_normal((9, 6))).fitted
            (False, True)
        """
        return self.components is not None

    @property
    def input_dim(self) -> int:
        """Dimension of the vectors this PCA projects.

        Example:
            >>> import numpy as np
            >>> PCAWhitening(dim=4).fit(np.random.default_rng(0).standard_normal((9, 6))).input_dim
            6
            >>> PCAWhitening(dim=4).input_dim
            Traceback (most recent call last):
              ...
            nightday.errors.PCAError: PCAWhitening is not fitted; call fit(vectors) or PCAWhitening.load(path)
        """
        self._check_fitted()
        assert self.components is not None
        return int(self.components.shape[1])

    @property
    def output_dim(self) -> int:
        """Dimension after projection (``dim`` capped by the training set).

        Example:
            >>> import numpy as np
            >>> vectors = np.random.default_rng(0).standard_normal((3, 6))
            >>> PCAWhitening(dim=4).fit(vectors).output_dim  # 3 vectors span 2 directions around their mean
            2
        """
        self._check_fitted()
        assert self.components is not None
        return int(self.components.shape[0])

    def _fingerprint(self) -> str:
        """A short hash of the fitted projection (eigenvalues, mean, shape, centring and a strided
        sample of the components): two fits on different vectors differ in it, a saved and
        loaded PCA does not. Cheap at 4096 x 16384 (a few hundred thousand values are hashed)."""
        import hashlib

        self._check_fitted()
        assert self.components is not None and self.mean is not None and self.eigenvalues is not None
        digest = hashlib.sha1(f"{self.components.shape} {self.center}".encode())
        for part in (self.eigenvalues, self.mean, self.components[:, ::61]):
            digest.update(np.ascontiguousarray(part, dtype=np.float32).tobytes())
        return digest.hexdigest()[:12]

    def _check_fitted(self) -> None:
        if self.components is None:
            raise PCAError("PCAWhitening is not fitted; call fit(vectors) or PCAWhitening.load(path)")

    def fit(self, vectors: np.ndarray, device: str | None = None) -> PCAWhitening:
        """Fit on ``(N, D)`` vectors; uses the N x N Gram matrix when N < D.

        Args:
            vectors: the training vectors, e.g. the references' raw VLADs.
            device: ``None`` (default) fits in numpy on the CPU; a torch device name
                (``"cuda"``, ``"cpu"``...) fits with torch there, in float64 (float32 on
                ``"mps"``, which has no float64): the Gram (or covariance) matrix and its
                eigendecomposition, most of the fit's work at thousands of references,
                then run where the encoder's batches do. The projection is the same up to
                the sign of each direction (which no distance sees) and float rounding.

        Raises:
            PCAError: fewer than two vectors, or non-finite values.

        Example:
            >>> import numpy as np
            >>> x = np.random.default_rng(0).standard_normal((40, 16)).astype(np.float32)
            >>> a, b = PCAWhitening(dim=6).fit(x), PCAWhitening(dim=6).fit(x, device="cpu")
            >>> bool(np.allclose(np.abs(a.transform(x)), np.abs(b.transform(x)), atol=1e-4))
            True
        """
        # numpy: one float64 copy, centred in place; torch: the device copy is the float64 one
        x = np.array(vectors, dtype=np.float64) if device is None else np.asarray(vectors, dtype=np.float32)
        if x.ndim != 2:
            raise ShapeError("PCAWhitening.fit input", x.shape, "(N, D)")
        n, d = x.shape
        if n < 2:
            raise PCAError(f"PCA needs at least 2 vectors to fit, got {n}")
        if not np.isfinite(x).all():
            raise PCAError("PCA training vectors contain NaN or inf (failed encodings?)")
        out = min(self.dim, d, n - 1)
        if out < self.dim:
            logger.warning("PCA dimension capped at %d (asked %d; %d vectors of dim %d)", out, self.dim, n, d)
        if device is None:
            mean, values, basis = _fit_numpy(x, out)
        else:
            mean, values, basis = _fit_torch(x, out, device)
        self.mean = mean.astype(np.float32)
        self.eigenvalues = values.astype(np.float32)
        self.components = (basis / np.sqrt(values + self.eps)).T.astype(np.float32)
        logger.info("fitted PCA-whitening %d -> %d on %d vectors%s", d, out, n,
                    "" if device is None else f" (torch, {device})")
        return self

    def transform(self, vectors: np.ndarray) -> np.ndarray:
        """Project, whiten and L2-normalise ``(N, D)`` or ``(D,)`` vectors.

        Raises:
            PCAError: not fitted, or fitted for another input dimension.

        Example:
            >>> import numpy as np
            >>> x = np.random.default_rng(0).standard_normal((30, 10)).astype(np.float32)
            >>> y = PCAWhitening(dim=4).fit(x).transform(x[0])
            >>> y.shape, round(float(np.linalg.norm(y)), 5)
            ((4,), 1.0)
        """
        self._check_fitted()
        assert self.components is not None and self.mean is not None
        x = np.asarray(vectors, dtype=np.float32)
        single = x.ndim == 1
        x2 = x[None] if single else x
        if x2.ndim != 2 or x2.shape[1] != self.input_dim:
            raise PCAError(
                f"PCA was fitted for {self.input_dim}-D vectors, got shape {x.shape}; "
                "refit it on vectors from the same encoder (vocabulary size x descriptor dim)"
            )
        if self.center:
            x2 = x2 - self.mean
        y = _project(x2, self.components)
        norms = np.linalg.norm(y, axis=1, keepdims=True)
        y = np.divide(y, norms, out=np.zeros_like(y), where=norms > 0)
        return y[0] if single else y

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Save to one ``.npz`` file holding the arrays and the config as JSON.

        Example:
            >>> import tempfile, numpy as np
            >>> x = np.random.default_rng(0).standard_normal((30, 10)).astype(np.float32)
            >>> pca = PCAWhitening(dim=4).fit(x)
            >>> path = pca.save(tempfile.mkdtemp() + "/pca.npz")
            >>> bool(np.allclose(PCAWhitening.load(path).transform(x), pca.transform(x)))
            True
        """
        self._check_fitted()
        assert self.components is not None and self.mean is not None and self.eigenvalues is not None
        from nightday.io import atomic_write

        path = Path(path)
        config = {"dim": self.dim, "center": self.center, "eps": self.eps, "format": _FORMAT}
        with atomic_write(path) as handle:
            np.savez(handle, components=self.components, mean=self.mean, eigenvalues=self.eigenvalues,
                     config=np.array(json.dumps(config)))
        return path

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> PCAWhitening:
        """Load a file written by :meth:`save`.

        Raises:
            PCAError: missing or malformed file.

        Example:
            >>> import numpy as np, tempfile
            >>> x = np.random.default_rng(0).standard_normal((30, 10)).astype(np.float32)
            >>> pca = PCAWhitening(dim=4).fit(x)
            >>> again = PCAWhitening.load(pca.save(tempfile.mkdtemp() + "/pca.npz"))
            >>> bool(np.allclose(again.transform(x), pca.transform(x)))
            True
        """
        path = Path(path)
        if not path.is_file():
            raise PCAError(f"{path}: no such PCA file")
        try:
            with np.load(path, allow_pickle=False) as data:
                config = json.loads(str(data["config"]))
                pca = cls(dim=int(config["dim"]), center=bool(config["center"]), eps=float(config["eps"]))
                pca.components = data["components"].astype(np.float32)
                pca.mean = data["mean"].astype(np.float32)
                pca.eigenvalues = data["eigenvalues"].astype(np.float32)
        except (OSError, KeyError, ValueError, IndexError, EOFError, zipfile.BadZipFile) as exc:
            raise PCAError(f"{path}: not a nightday PCA file, or truncated ({type(exc).__name__}: {exc}); "
                           "refit it with PCAWhitening.fit and save it again") from exc
        if config.get("format", _FORMAT) != _FORMAT:
            raise PCAError(f"{path}: unsupported PCA file format {config.get('format')!r}, expected {_FORMAT}")
        comps, mean = pca.components, pca.mean
        if comps.ndim != 2 or mean.shape != (comps.shape[1],) or pca.eigenvalues.shape != (comps.shape[0],):
            raise PCAError(f"{path}: inconsistent PCA arrays (components {comps.shape}, mean {mean.shape}, "
                           f"eigenvalues {pca.eigenvalues.shape})")
        return pca

    def __repr__(self) -> str:
        shape = f"{self.input_dim}->{self.output_dim}" if self.fitted else "unfitted"
        return f"PCAWhitening({shape}, center={self.center})"


def _fit_numpy(x: np.ndarray, out: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean, top ``out`` eigenvalues and unit eigenvectors ``(D, out)`` of float64 ``x``'s covariance
    (``x`` is centred in place)."""
    n, d = x.shape
    mean = x.mean(axis=0)
    xc = x
    xc -= mean  # x is fit()'s own copy
    if n < d:
        gram = xc @ xc.T / (n - 1)
        values, vectors_small = np.linalg.eigh(gram)
        order = np.argsort(values)[::-1][:out]
        values = np.maximum(values[order], 0.0)
        basis = xc.T @ vectors_small[:, order]
        basis /= np.maximum(np.linalg.norm(basis, axis=0, keepdims=True), 1e-300)
    else:
        cov = xc.T @ xc / (n - 1)
        values, basis = np.linalg.eigh(cov)
        order = np.argsort(values)[::-1][:out]
        values = np.maximum(values[order], 0.0)
        basis = basis[:, order]
    return mean, values, basis


def _fit_torch(x: np.ndarray, out: int, device: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_fit_numpy` with torch on ``device`` (float64; float32 on MPS)."""
    import torch

    from nightday.vlad._dsift import resolve_device

    dev = torch.device(resolve_device(device))
    dtype = torch.float32 if dev.type == "mps" else torch.float64
    n, d = x.shape
    with torch.no_grad():
        xt = torch.from_numpy(x).to(dev, dtype)
        mean = xt.mean(dim=0)
        xt -= mean  # in place: the centred copy is the only one kept on the device
        if n < d:
            values, vectors_small = torch.linalg.eigh(xt @ xt.T / (n - 1))
            order = torch.argsort(values, descending=True)[:out]
            values = values[order].clamp_min(0.0)
            basis = xt.T @ vectors_small[:, order]
            basis /= basis.norm(dim=0, keepdim=True).clamp_min(1e-300 if dtype == torch.float64 else 1e-30)
        else:
            values, basis = torch.linalg.eigh(xt.T @ xt / (n - 1))
            order = torch.argsort(values, descending=True)[:out]
            values = values[order].clamp_min(0.0)
            basis = basis[:, order]
        return (mean.cpu().double().numpy(), values.cpu().double().numpy(), basis.cpu().double().numpy())


def _project(x: np.ndarray, components: np.ndarray) -> np.ndarray:
    """``x @ components.T`` with torch's matmul (MKL on torch's own thread pool), not numpy's.

    numpy's OpenBLAS keeps its threads spinning for a while after each call; on a machine
    whose cores torch's threads also use (the torch DenseVLAD backend), one projection
    per image slowed the *next* image's torch work by half (2-thread encode 192 -> 295 ms).
    Same values up to float32 summation order.
    """
    import torch

    with torch.no_grad():
        return (torch.from_numpy(np.ascontiguousarray(x)) @ torch.from_numpy(components).T).numpy()

"""Consensus on the switching frequency, eq. (10), integrated stably for any N and step.

``df_i/dt = W Σ_{j∈N(i)} (f_j − f_i)``, i.e. ``df/dt = −W L f`` with ``L`` the graph
Laplacian. On the complete graph (the paper's case) the eigenvalues of ``W L`` are 0 and
``W N``: for N = 10⁴ an explicit Euler step needs ``dt < 2/(W N)``. tclfleet never uses Euler:

* complete graph — exact solution ``f(t+h) = f̄ + (f(t) − f̄) e^{−W N h}``;
* any other graph — backward Euler ``(I + h W L) f⁺ = f``, unconditionally stable and
  monotone, and mean-preserving because ``1ᵀ L = 0``; the sparse LU factor is computed once.

These are the centralised, loss-free forms used by the population simulator. The networked
agent reaches the same mean by ratio consensus over lossy links (``edge_agent.gossip``).

References
----------
.. [1] K. Singh, P. Bajaria, eq. (8)–(10).
.. [2] R. Olfati-Saber, J. A. Fax, R. M. Murray, "Consensus and cooperation in networked
   multi-agent systems", Proc. IEEE 95 (2007).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:  # scipy is imported lazily: an agent process never needs it (memory per agent)
    import scipy.sparse as sp


def complete_graph_step(f: ArrayLike, W: float, h: float) -> NDArray[np.float64]:
    """Exact eq. (10) on the complete graph over ``h`` seconds.

    Parameters
    ----------
    f : array_like
        Frequencies, Hz.
    W : float
        Edge weight, 1/s.
    h : float
        Step, s.
    """
    f = np.asarray(f, dtype=float)
    mean = f.mean()
    return mean + (f - mean) * np.exp(-W * f.size * h)


def laplacian(n: int, edges: Sequence[tuple[int, int]] | NDArray[np.int64]) -> Any:
    """Graph Laplacian ``L = D − A`` of an undirected graph on ``n`` nodes (scipy CSR)."""
    import scipy.sparse as sp

    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    e = e[e[:, 0] != e[:, 1]]
    rows = np.concatenate([e[:, 0], e[:, 1]])
    cols = np.concatenate([e[:, 1], e[:, 0]])
    A = sp.coo_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n)).tocsr()
    A.data[:] = 1.0  # duplicate edges count once
    deg = np.asarray(A.sum(axis=1)).ravel()
    return (sp.diags(deg) - A).tocsr()


class ImplicitConsensus:
    """Backward-Euler integrator of eq. (10) on a fixed sparse graph.

    Parameters
    ----------
    L : scipy.sparse matrix
        Graph Laplacian (:func:`laplacian`).
    W : float
        Edge weight, 1/s.
    h : float
        Step, s.
    """

    def __init__(self, L: sp.spmatrix, W: float, h: float) -> None:
        import scipy.sparse as sp
        import scipy.sparse.linalg as spla

        n = L.shape[0]
        self._lu = spla.splu((sp.identity(n, format="csc") + (W * h) * L.tocsc()).tocsc())

    def step(self, f: ArrayLike) -> NDArray[np.float64]:
        """``f⁺ = (I + h W L)^{-1} f``."""
        return self._lu.solve(np.asarray(f, dtype=float))


def spectral_gap(L: sp.spmatrix) -> float:
    """Algebraic connectivity λ₂ of a Laplacian (dense for small graphs)."""
    import scipy.sparse.linalg as spla

    n = L.shape[0]
    if n < 2:
        return 0.0
    if n <= 2000:
        ev = np.linalg.eigvalsh(L.toarray())
        return float(ev[1])
    vals = spla.eigsh(L.asfptype(), k=2, sigma=-1e-6, which="LM", return_eigenvectors=False)
    return float(np.sort(vals)[1])

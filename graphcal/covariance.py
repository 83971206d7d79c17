"""Selected blocks of a covariance (the inverse of a sparse information matrix), never dense.

The adjustment needs only a few blocks of the inverse of its information matrix N: the boresight
and lever-arm blocks, every node's 6x6 diagonal block (its sigmas) and, for the variance
components, the blocks of consecutive nodes that a Gauss-Markov chain row couples. All of them lie
inside the cliques of the Bayes tree that gtsam's multifrontal elimination makes of N. Each clique
is a conditional density R x_F + S x_S = d of its frontal variables F given its separator S, and
the separator's joint covariance is part of its parent clique's. So, from the roots down,

    Sigma_FS = -R^-1 S Sigma_SS,    Sigma_FF = R^-1 R^-T - Sigma_FS (R^-1 S)^T

gives every clique's joint covariance over F and S: the selected inverse on the factor's fill
pattern, in time and memory linear in the number of cliques (Takahashi's recursion on the tree).
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


@dataclass
class _Clique:
    keys: list[int]
    offset: dict[int, int]  # key -> first row of its block in sigma
    sigma: Array  # joint covariance of the clique's variables (once its children are done:
    # the rows of its frontal variables only)
    n_front: int  # dimension of the frontal variables


class CliqueCovariance:
    """Covariance blocks from a GaussianBayesTree (see the module docstring).

    ``dims`` gives every variable's dimension; ``block(k1, k2)`` is cov(x_k1, x_k2) for any two
    variables that share a clique (every pair that shares a factor does). A clique keeps its
    whole joint covariance only until its children have taken their separators' from it, then
    the rows of its frontal variables: memory about 8 x 6 x (clique dimension) bytes a node.
    """

    def __init__(self, tree: gtsam.GaussianBayesTree, dims: dict[int, int]) -> None:
        self.dims = dims
        self._clique_of: dict[int, int] = {}  # key -> id of the clique where it is frontal
        nodes: dict[int, gtsam.GaussianBayesTreeClique] = {}
        for key in dims:
            clique = tree[key]
            first = clique.conditional().firstFrontalKey()
            nodes.setdefault(first, clique)
            self._clique_of[key] = first
        parent: dict[int, int | None] = {}
        for first, clique in nodes.items():
            up = clique.parent()
            parent[first] = None if up is None else up.conditional().firstFrontalKey()
        waiting = dict.fromkeys(parent, 0)  # children still to take their separator
        for up in parent.values():
            if up is not None:
                waiting[up] += 1
        self._cliques: dict[int, _Clique] = {}
        for first in self._top_down(parent):
            self._cliques[first] = self._clique(nodes[first].conditional(), parent[first])
            for c in (first, parent[first]):
                if c is None:
                    continue
                if c != first:
                    waiting[c] -= 1
                if waiting[c] == 0:
                    done = self._cliques[c]
                    done.sigma = done.sigma[:done.n_front].copy()

    @staticmethod
    def _top_down(parent: dict[int, int | None]) -> list[int]:
        """Clique ids ordered so that every parent comes before its children."""
        depth: dict[int, int] = {}
        for start in parent:
            path = []
            c: int | None = start
            while c is not None and c not in depth:
                path.append(c)
                c = parent[c]
            d = -1 if c is None else depth[c]
            for c in reversed(path):
                d += 1
                depth[c] = d
        return sorted(parent, key=depth.__getitem__)

    def _clique(self, cond: gtsam.GaussianConditional, parent: int | None) -> _Clique:
        keys = [int(k) for k in cond.keys()]  # noqa: SIM118 (a gtsam KeyVector)
        R = cond.R()
        model = cond.get_model()
        sig = None if model is None else np.asarray(model.sigmas())  # whiten the rows
        # R is upper triangular: R^-1 by blocks (a third of a general solve's work), the
        # rows' sigmas folded in
        n_front = R.shape[0]
        R_inv = upper_triangular_inverse(R)
        if sig is not None:
            R_inv *= sig[None, :]
        offset, at = {}, 0
        for k in keys:
            offset[k] = at
            at += self.dims[k]
        if parent is None or at == n_front:
            return _Clique(keys, offset, R_inv @ R_inv.T, n_front)
        up = self._cliques[parent]
        cols = np.concatenate([np.arange(up.offset[k], up.offset[k] + self.dims[k])
                               for k in keys if offset[k] >= n_front])
        sigma = np.empty((at, at))
        sigma_ss = sigma[n_front:, n_front:]
        sigma_ss[:] = up.sigma[np.ix_(cols, cols)]
        X = R_inv @ (cond.S() if sig is None else cond.S() / sig[:, None])
        sigma_fs = sigma[:n_front, n_front:]
        np.matmul(-X, sigma_ss, out=sigma_fs)
        sigma[n_front:, :n_front] = sigma_fs.T
        sigma[:n_front, :n_front] = R_inv @ R_inv.T - sigma_fs @ X.T
        return _Clique(keys, offset, sigma, n_front)

    def clique_sizes(self) -> list[int]:
        """Dimension of every clique (frontal and separator): cost and memory go as its cube
        and square, summed over the cliques."""
        return [c.sigma.shape[1] for c in self._cliques.values()]

    @property
    def nbytes(self) -> int:
        """Memory the kept blocks take."""
        return sum(c.sigma.nbytes for c in self._cliques.values())

    def block(self, k1: int, k2: int | None = None) -> Array:
        """cov(x_k1, x_k2) (d1, d2); cov(x_k1) when k2 is None."""
        k2 = k1 if k2 is None else k2
        for row, col in ((k1, k2), (k2, k1)):  # the rows: a frontal variable of its clique
            c = self._cliques[self._clique_of[row]]
            if col in c.offset:
                i, j = c.offset[row], c.offset[col]
                out = c.sigma[i:i + self.dims[row], j:j + self.dims[col]]
                return out if row == k1 else out.T
        raise KeyError(f"variables {k1} and {k2} share no clique: their covariance was not kept")


def upper_triangular_inverse(R: Array, leaf: int = 64) -> Array:
    """The inverse of an upper triangular matrix by halves: [[A, B], [0, D]]^-1 is
    [[A^-1, -A^-1 B D^-1], [0, D^-1]], so most of the work is matrix products (about 2 n^3 / 3
    flops against a general solve's 8 n^3 / 3); blocks of at most ``leaf`` rows by numpy's inv.
    The cliques of a city's Bayes tree reach thousands of rows."""
    n = R.shape[0]
    if n <= leaf:
        return np.linalg.inv(R)
    h = n // 2
    out = np.zeros((n, n))
    A_inv = out[:h, :h] = upper_triangular_inverse(R[:h, :h], leaf)
    D_inv = out[h:, h:] = upper_triangular_inverse(R[h:, h:], leaf)
    out[:h, h:] = -(A_inv @ R[:h, h:]) @ D_inv
    return out


def fill_reducing_ordering(graph: gtsam.GaussianFactorGraph | gtsam.NonlinearFactorGraph,
                           last: list[int]) -> gtsam.Ordering:
    """COLAMD over every variable but ``last``, then those (for a linear or nonlinear graph).

    ``last`` are the mounting variables, in every observation: a variable in every factor is a
    dense column, which makes gtsam's COLAMD quadratic in the drive (1.2 s at 24,000 nodes,
    0.05 s without it); they come last in any good ordering.
    """
    skip = set(last)
    symbolic = gtsam.SymbolicFactorGraph()
    for i in range(graph.size()):
        keys = [int(k) for k in graph.at(i).keys() if int(k) not in skip]  # noqa: SIM118
        if keys:
            symbolic.push_back(gtsam.SymbolicFactor.FromKeys(keys))
    order = (gtsam.Ordering.ColamdSymbolicFactorGraph(symbolic) if symbolic.size()
             else gtsam.Ordering())
    for key in last:
        order.push_back(key)
    return order


def information_diagonal(graph: gtsam.GaussianFactorGraph, key: int, dims: dict[int, int]
                         ) -> Array:
    """Diagonal of the information matrix's block of one variable, from its (whitened) factors."""
    out = np.zeros(dims[key])
    for i in range(graph.size()):
        factor = graph.at(i)
        keys = [int(k) for k in factor.keys()]  # noqa: SIM118 (a gtsam KeyVector)
        if key not in keys:
            continue
        A, _ = factor.jacobian()
        col = int(sum(dims[k] for k in keys[:keys.index(key)]))
        out += np.sum(A[:, col:col + dims[key]] ** 2, axis=0)
    return out

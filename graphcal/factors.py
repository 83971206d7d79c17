"""The correspondence factor: the seed's symmetric patch distance, every point with its own time.

For a pair of patches A (run a) and B (run b) with mean normal m, the residual is

    r = m . (mean_{i in B} x_i - mean_{j in A} x_j)

where every x is a patch point georeferenced rigorously at its own shot time with the current
boresight and the trajectory correction interpolated between its two nodes (graphcal.model).
With m fixed between re-associations this equals the seed's ((P2 - P1).n1 + (P2 - P1).n2) / 2.
Analytic Jacobians: tests/test_factors.py compares them with numerical derivatives.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from numpy.typing import NDArray

from graphcal.model import rotate_vectors
from graphcal.rotations import rpy_jacobians, rpy_to_matrix, so3_left_jacobian

Array = NDArray[np.float64]


@dataclass
class PairData:
    """Everything one correspondence factor needs, for P points of both patches.

    u : (P, 3) C x_scanner.  R_nav, p_nav : (P, 3, 3), (P, 3) navigation pose at each shot.
    coef : (P,) -1/n_A for A's points, +1/n_B for B's.  slot0, slot1 : (P,) which of the factor's
    nodes bracket each shot, alpha : (P,) fraction towards slot1.  scanner : (P,) slot of the
    point's scanner among the factor's scanners.  normal : (3,) mean normal m.
    """

    u: Array
    R_nav: Array
    p_nav: Array
    coef: Array
    slot0: NDArray[np.int64]
    slot1: NDArray[np.int64]
    alpha: Array
    scanner: NDArray[np.int64]
    normal: Array
    n_nodes: int
    n_scanners: int

    def evaluate(self, nodes: Array, rpy: Array, lever: Array, jacobians: bool = False
                 ) -> tuple[float, Array | None, Array | None, Array | None]:
        """Residual (m) and optionally its Jacobians w.r.t. nodes (J, 6), rpy (L, 3), lever (L, 3).

        nodes : (J, 6) the factor's node values [theta, d]; rpy, lever : (L, 3) per scanner slot.
        """
        a = self.alpha[:, None]
        v = nodes[self.slot0] * (1.0 - a) + nodes[self.slot1] * a
        theta, d = v[:, :3], v[:, 3:]
        R_bore = rpy_to_matrix(rpy[:, 0], rpy[:, 1], rpy[:, 2])  # (L, 3, 3)
        x_body = np.einsum("nij,nj->ni", R_bore[self.scanner], self.u) + lever[self.scanner]
        y = np.einsum("nij,nj->ni", self.R_nav, x_body)
        z = rotate_vectors(theta, y)
        x = self.p_nav + d + z
        r = float(self.normal @ (self.coef @ x))
        if not jacobians:
            return r, None, None, None

        g = self.coef[:, None] * self.normal[None, :]  # dr/dx_i, (P, 3)
        d_theta = np.einsum("ni,nij->nj", np.cross(z, g), so3_left_jacobian(theta))
        per_point = np.concatenate([d_theta, g], axis=1)  # dr/dv_i, (P, 6)
        J_nodes = np.zeros((self.n_nodes, 6))
        np.add.at(J_nodes, self.slot0, per_point * (1.0 - a))
        np.add.at(J_nodes, self.slot1, per_point * a)

        # Pull g back into the body frame: dr/dx_body_i = R_nav_i^T Exp(theta_i)^T g_i.
        w = np.einsum("nji,nj->ni", self.R_nav, rotate_vectors(-theta, g))
        J_lever = np.zeros((self.n_scanners, 3))
        np.add.at(J_lever, self.scanner, w)
        J_rpy = np.zeros((self.n_scanners, 3))
        outer = np.zeros((self.n_scanners, 3, 3))
        np.add.at(outer, self.scanner, w[:, :, None] * self.u[:, None, :])
        for s in range(self.n_scanners):
            dR = rpy_jacobians(rpy[s])
            J_rpy[s] = [np.sum(outer[s] * dRk) for dRk in dR]
        return r, J_nodes, J_rpy, J_lever


@dataclass
class FactorKeys:
    """Which of a factor's quantities are variables (a gtsam key) and which are held constant."""

    node_keys: list[int] | None  # None: trajectory held as given
    node_values: Array  # (J, 6) constants when node_keys is None
    rpy_keys: list[int | None]  # per scanner slot; None: boresight held
    rpy_values: Array  # (L, 3)
    lever_keys: list[int | None]
    lever_values: Array  # (L, 3)

    def ordered(self) -> list[int]:
        keys = list(self.node_keys or [])
        keys += [k for k in self.rpy_keys if k is not None]
        keys += [k for k in self.lever_keys if k is not None]
        return keys


def make_custom_factor(data: PairData, keys: FactorKeys, noise: gtsam.noiseModel.Base
                       ) -> gtsam.CustomFactor:
    """A gtsam.CustomFactor for one correspondence, Jacobians in the order of ``keys.ordered()``."""
    ordered = keys.ordered()

    def error(_: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None
              ) -> np.ndarray:
        nodes = (keys.node_values if keys.node_keys is None
                 else np.stack([values.atVector(k) for k in keys.node_keys]))
        rpy = keys.rpy_values.copy()
        for s, k in enumerate(keys.rpy_keys):
            if k is not None:
                rpy[s] = values.atVector(k)
        lever = keys.lever_values.copy()
        for s, k in enumerate(keys.lever_keys):
            if k is not None:
                lever[s] = values.atVector(k)
        r, J_nodes, J_rpy, J_lever = data.evaluate(nodes, rpy, lever, jacobians=H is not None)
        if H is not None:
            i = 0
            if keys.node_keys is not None:
                for j in range(len(keys.node_keys)):
                    H[i] = J_nodes[j][None, :]
                    i += 1
            for s, k in enumerate(keys.rpy_keys):
                if k is not None:
                    H[i] = J_rpy[s][None, :]
                    i += 1
            for s, k in enumerate(keys.lever_keys):
                if k is not None:
                    H[i] = J_lever[s][None, :]
                    i += 1
        return np.array([r])

    return gtsam.CustomFactor(noise, ordered, error)

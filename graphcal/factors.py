"""The correspondence factor: the seed's symmetric patch distance, every point with its own time.

For a pair of patches A (run a) and B (run b) with mean normal m, the residual is

    r = m . (mean_{i in B} x_i - mean_{j in A} x_j)

where every x is a patch point georeferenced at its own shot time with the current boresight and
the trajectory correction interpolated between its two nodes (graphcal.model). With m fixed between
re-associations this is the seed's ((P2 - P1).n1 + (P2 - P1).n2) / 2.

The corrections are small rotations (below 1e-3 rad even under weak GNSS), so the factor uses
Exp(theta) = I + [theta]x: the dropped term is below |theta|^2 x range / 2 = 0.015 mm at 30 m.
Then the residual is a sum over points of terms linear in the node values, and every per-point
sum can be formed once per association, vectorised over all correspondences:

    r = P0 + m . Y0 + m . sum_j W_j d_j + sum_j theta_j . (Y_j x m)
    Y0 = sum_s T_s : R_s + b_s a_s,   Y_j = sum_s T_js : R_s + b_js a_s

with R_s = R_bore(rpy_s) C-free (u = C x_scanner), a_s the lever arm, and T, b sums of
c_i w_ij R_nav_i (x) u_i and c_i w_ij R_nav_i over the points i (coefficient c_i = -1/n_A or
+1/n_B, node weight w_ij). Each point still has its own pose: this is exact for the small-angle
model, not a rigid-patch shortcut. Analytic Jacobians; tests compare them with numerical ones.

Where the runs carry the navigation's velocity and angular rate (a spinning lidar whose clock
offset is a variable), the sums also hold those of the points' motion, and the residual gains the
clock offset's term, linear in it, with its Jacobian (:class:`PairSums`).

Two ways into gtsam: :func:`make_custom_factor`, one CustomFactor per correspondence (the
reference, one Python call per correspondence and linearisation), and :func:`make_block_factor`,
one CustomFactor for a block of correspondences whose residuals and Jacobians
:meth:`PairSums.rows` forms at once (one Python call per block). The sums are formed per patch
(a patch in several correspondences is summed once), then per correspondence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import gtsam
import numpy as np
from numpy.typing import NDArray

from graphcal.model import RunGeometry

Array = NDArray[np.float64]


@dataclass
class PairSums:
    """The per-point sums of M correspondences (J node slots, S scanner slots at most).

    p0 : (M,) m . sum_i c_i p_nav_i.  normal : (M, 3).  W : (M, J).  T0 : (M, S, 3, 3, 3) and
    b0 : (M, S, 3, 3), the sums over all node slots of Tj (M, J, S, 3, 3, 3) and bj
    (M, J, S, 3, 3).  TX : (M, S, 3 J, 12), [Tj, bj] crossed with m, node slots and the point
    axis flattened: Yj x m = TX v for v = [R flattened, lever] (12,) per scanner slot. Tj and bj
    themselves are not kept (the rows need TX alone, half their size); ``reference`` keeps what
    rebuilds them for one correspondence (:meth:`factor`, the per-correspondence factor).
    nodes : (M, J) global node index or -1.  scanners : (M, S) scanner index or -1.
    V0 : (M, S, 3), Tw0 : (M, S, 3, 3, 3), bw0 : (M, S, 3, 3), or None: the sums of c_i v_i,
    c_i [w_i]x R_nav_i (x) u_i and c_i [w_i]x R_nav_i over the points of runs that carry the
    navigation's rates (graphcal.model.RunGeometry). With them a scanner's clock offset dt is
    a variable: a point moves by -dt (v_i + w_i x y_i), y_i = R_nav_i (R u_i + a), so the
    residual gains -dt m . (V0 + Tw0 : R + bw0 a).
    The value-free products :meth:`rows` uses are formed on first use and kept (the arrays are
    not to be changed afterwards; :meth:`subset` makes new sums).
    """

    p0: Array
    normal: Array
    W: Array
    T0: Array
    b0: Array
    TX: Array
    nodes: NDArray[np.int64]
    scanners: NDArray[np.int64]
    V0: Array | None = None
    Tw0: Array | None = None
    bw0: Array | None = None
    reference: PatchSlotSums | None = None
    source_rows: NDArray[np.int64] | None = None  # rows of ``reference``, None: the same rows
    _cache: dict | None = field(default=None, init=False, repr=False, compare=False)

    def __len__(self) -> int:
        return len(self.p0)

    def residuals(self, all_nodes: Array, rpy: Array, lever: Array,
                  offset: Array | None = None) -> Array:
        """(M,) residuals, vectorised; all_nodes (G, 6), rpy and lever (n_scanners, 3),
        offset (n_scanners,) the clock offsets' changes (used with the rate sums only)."""
        return self.rows(all_nodes, rpy, lever, jacobians=False, offset=offset)[0]

    @property
    def has_rates(self) -> bool:
        """Whether the sums carry the navigation's rates (a clock offset can be a variable)."""
        return self.V0 is not None

    def rows(self, all_nodes: Array, rpy: Array, lever: Array, jacobians: bool = True,
             offset: Array | None = None
             ) -> tuple[Array, Array | None, Array | None, Array | None, Array | None]:
        """Residuals and Jacobians of every correspondence at once (the vectorised evaluate).

        all_nodes (G, 6) indexed by ``nodes``; rpy and lever (n_scanners, 3) and offset
        (n_scanners,) indexed by ``scanners``. Returns r (M,) and, with ``jacobians``, J_nodes
        (M, J, 6) per node slot, J_rpy (M, S, 3), J_lever (M, S, 3) and J_offset (M, S) (None
        without the rate sums) per scanner slot (zero in unused slots).
        With m the normal, the parts that do not depend on the values are formed once
        (:meth:`_constants`); the rest are matrix products with each scanner's R and lever.
        """
        c = self._constants()
        M, J = self.W.shape
        V = all_nodes[c["node_index"]]  # unused slots: any node, their sums are zero
        theta = V[..., :3].reshape(M, 1, 3 * J)
        mY0 = self.p0.copy()
        Ym = np.zeros((M, 3 * J))  # Yj x m, node slots flattened
        J_rpy = np.zeros((M, self.scanners.shape[1], 3)) if jacobians else None
        J_lever = np.zeros_like(J_rpy) if jacobians else None
        J_offset = (np.zeros((M, self.scanners.shape[1])) if jacobians and self.has_rates
                    else None)
        for s, k, on in c["slots"]:
            v = np.concatenate((_rpy_matrix(rpy[k]).ravel(), lever[k]))  # R flattened, lever
            TX = self.TX[:, s]
            part_Ym = TX @ v
            part_mY0 = c["m0"][:, s] @ v
            if jacobians:
                # d/dv of theta . (Yj x m) + m . Y0: theta . (TX) + m0
                G = c["m0"][:, s] + (theta @ TX)[:, 0]
            if self.has_rates:
                # -dt m . (V0 + Tw0 : R + bw0 a): the residual's rate of change with the offset
                dt = 0.0 if offset is None else float(offset[k])
                a = c["mv"][:, s] + c["mw0"][:, s] @ v
                part_mY0 -= dt * a
                if jacobians:
                    G = G - dt * c["mw0"][:, s]
                    part_offset = -a
            if jacobians:
                part_rpy = G[:, :9] @ _rpy_matrix_derivatives(rpy[k]).reshape(3, 9).T
                part_lever = G[:, 9:]
            if on is not None:
                part_Ym, part_mY0 = part_Ym * on[:, None], part_mY0 * on
                if jacobians:
                    part_rpy, part_lever = part_rpy * on[:, None], part_lever * on[:, None]
                    if self.has_rates:
                        part_offset = part_offset * on
            Ym += part_Ym
            mY0 += part_mY0
            if jacobians:
                J_rpy[:, s] += part_rpy
                J_lever[:, s] += part_lever
                if self.has_rates:
                    J_offset[:, s] += part_offset
        r = (mY0 + np.einsum("mja,mja->m", c["Wm"], V[..., 3:])
             + np.einsum("mk,mk->m", theta[:, 0], Ym))
        if not jacobians:
            return r, None, None, None, None
        return (r, np.concatenate([Ym.reshape(M, J, 3), c["Wm"]], axis=-1), J_rpy, J_lever,
                J_offset)

    def _constants(self) -> dict:
        """What :meth:`rows` needs that depends on the sums alone (made once per PairSums).

        Per scanner slot, the sums are contracted with v = [R flattened, lever] (12,):
        with TX (the sums' own), Yj x m = TX v and, as theta . (Y x m) = Y . (m x theta), the
        Jacobian of theta . (Yj x m) by v is theta . TX; m0 : m . [T0, b0], (M, S, 12), so
        m . Y0 = m0 v; Wm : W m (M, J, 3); slots : (scanner slot, scanner, row mask or None
        when every row has it); node_index : the node of every slot (0 where unused).
        """
        if self._cache is None:
            self._cache = self._products()
        if "slots" not in self._cache:
            slots = []
            for s in range(self.scanners.shape[1]):
                for k in np.unique(self.scanners[:, s]):
                    if k >= 0:
                        on = self.scanners[:, s] == k
                        slots.append((s, int(k), None if on.all() else on.astype(np.float64)))
            self._cache["slots"] = slots
            self._cache["node_index"] = np.where(self.nodes >= 0, self.nodes, 0)
        return self._cache

    def _products(self) -> dict[str, Array]:
        """The per-row products of :meth:`_constants` (rows of a subset are rows of these)."""
        m = self.normal
        M, S = self.T0.shape[:2]
        T0 = np.concatenate([self.T0.reshape(M, S, 3, 9), self.b0], axis=-1)  # (M, S, 3, 12)
        out = {
            "m0": np.einsum("ma,msak->msk", m, T0),
            "Wm": self.W[..., None] * m[:, None, :],
        }
        if self.has_rates:
            Tw = np.concatenate([self.Tw0.reshape(M, S, 3, 9), self.bw0], axis=-1)
            out["mw0"] = np.einsum("ma,msak->msk", m, Tw)
            out["mv"] = np.einsum("ma,msa->ms", m, self.V0)
        return out

    def subset(self, index: NDArray[np.int64] | slice, nodes: NDArray[np.int64] | None = None
               ) -> PairSums:
        """The sums of the correspondences ``index`` (rows of every array), with their node
        slots renumbered to ``nodes`` (len(index), J) when given (e.g. a block's own nodes).
        A slice gives views of these sums' arrays (and of their products), not copies."""
        rates = ((None,) * 3 if not self.has_rates
                 else (self.V0[index], self.Tw0[index], self.bw0[index]))
        source = None
        if self.reference is not None:
            source = (np.arange(len(self))[index] if self.source_rows is None
                      else self.source_rows[index])
        out = PairSums(self.p0[index], self.normal[index], self.W[index], self.T0[index],
                       self.b0[index], self.TX[index],
                       self.nodes[index] if nodes is None else nodes, self.scanners[index],
                       *rates, reference=self.reference, source_rows=source)
        if self._cache is not None:
            out._cache = {k: self._cache[k][index] for k in ("m0", "Wm", "mw0", "mv")
                          if k in self._cache}
        return out

    def factor(self, c: int) -> PairFactorData:
        """The data of correspondence c, trimmed to its real node and scanner slots (the sums
        must keep their ``reference``: :func:`pair_sums` with ``reference=True``)."""
        if self.reference is None:
            raise ValueError("these sums keep no per-correspondence reference: form them with "
                             "pair_sums(..., reference=True)")
        J = int((self.nodes[c] >= 0).sum())
        S = int((self.scanners[c] >= 0).sum())
        row = c if self.source_rows is None else int(self.source_rows[c])
        Tj, bj = self.reference.node_sums(row, self.W.shape[1], self.T0.shape[1])
        return PairFactorData(float(self.p0[c]), self.normal[c], self.W[c, :J],
                              self.T0[c, :S], self.b0[c, :S], Tj[:J, :S], bj[:J, :S],
                              self.nodes[c, :J], self.scanners[c, :S])


@dataclass(frozen=True)
class PatchSlotSums:
    """What rebuilds one correspondence's Tj and bj (see :class:`PairSums`): per patch and node
    slot the sums of w R_nav (x) u (P, 3, 3, 3) and w R_nav (P, 3, 3), and per side of the
    correspondences (a, then b) the entries each correspondence takes from them."""

    Tp: Array
    bp: Array
    # per side: start (M + 1,), flat (E,), slot (E,), coef (M,), scanner slot (M,)
    sides: tuple[tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64], Array,
                       NDArray[np.int64]], ...]

    def node_sums(self, c: int, J: int, S: int) -> tuple[Array, Array]:
        """Tj (J, S, 3, 3, 3) and bj (J, S, 3, 3) of correspondence c."""
        Tj = np.zeros((J, S, 3, 3, 3))
        bj = np.zeros((J, S, 3, 3))
        for start, flat, slot, coef, scanner_slot in self.sides:
            e = slice(start[c], start[c + 1])
            Tj[slot[e], scanner_slot[c]] += coef[c] * self.Tp[flat[e]]
            bj[slot[e], scanner_slot[c]] += coef[c] * self.bp[flat[e]]
        return Tj, bj


@dataclass
class PairFactorData:
    """One correspondence's sums (see :class:`PairSums`), J nodes and S scanners."""

    p0: float
    normal: Array
    W: Array
    T0: Array
    b0: Array
    Tj: Array
    bj: Array
    nodes: NDArray[np.int64]
    scanners: NDArray[np.int64]

    def __post_init__(self) -> None:
        J, S = self.Tj.shape[0], self.Tj.shape[1]
        self._T0 = np.ascontiguousarray(self.T0.reshape(S, 3, 9))
        self._Tj = np.ascontiguousarray(self.Tj.reshape(J, S, 3, 9))
        self._bj_flat = np.ascontiguousarray(self.bj.transpose(1, 0, 2, 3).reshape(S, J * 3, 3))
        self._Wm = self.W[:, None] * self.normal[None, :]

    def evaluate(self, nodes: Array, rpy: Array, lever: Array, jacobians: bool = False
                 ) -> tuple[float, Array | None, Array | None, Array | None]:
        """Residual (m) and optionally Jacobians w.r.t. nodes (J, 6), rpy (S, 3), lever (S, 3).

        nodes : (J, 6) values [theta, d] of this factor's nodes; rpy, lever : (S, 3).
        Small arrays: written for few numpy calls, since it runs in every factor linearisation.
        """
        m = self.normal
        theta, d = nodes[:, :3], nodes[:, 3:]
        S = len(rpy)
        M4 = np.empty((S, 9, 4))  # per scanner: R flattened, then dR/droll, dR/dpitch, dR/dyaw
        for s in range(S):
            M4[s, :, 0] = _rpy_matrix(rpy[s]).ravel()
            if jacobians:
                M4[s, :, 1:] = _rpy_matrix_derivatives(rpy[s]).reshape(3, 9).T
        A0 = [self._T0[s] @ M4[s] for s in range(S)]  # (3, 4)
        Aj = [self._Tj[:, s] @ M4[s] for s in range(S)]  # (J, 3, 4)
        Y0 = sum(A0[s][:, 0] + self.b0[s] @ lever[s] for s in range(S))
        Yj = sum(Aj[s][:, :, 0] + self.bj[:, s] @ lever[s] for s in range(S))
        Ym = _cross(Yj, m)
        r = float(self.p0 + m @ Y0 + np.sum(self._Wm * d) + np.sum(theta * Ym))
        if not jacobians:
            return r, None, None, None
        J_nodes = np.concatenate([Ym, self._Wm], axis=1)
        m_theta = -_cross(theta, m).ravel()  # m x theta, flattened (J * 3,)
        J_rpy = np.empty((S, 3))
        J_lever = np.empty((S, 3))
        for s in range(S):
            J_rpy[s] = m @ A0[s][:, 1:] + m_theta @ Aj[s][:, :, 1:].reshape(-1, 3)
            J_lever[s] = m @ self.b0[s] + m_theta @ self._bj_flat[s]
        return r, J_nodes, J_rpy, J_lever


def _cross(a: Array, b: Array) -> Array:
    """a x b for (J, 3) rows a and one (3,) vector b (np.cross costs more at this size)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[2] - a[:, 2] * b[1]
    out[:, 1] = a[:, 2] * b[0] - a[:, 0] * b[2]
    out[:, 2] = a[:, 0] * b[1] - a[:, 1] * b[0]
    return out


def _rpy_matrix(rpy: Array) -> Array:
    """Rz(y) Ry(p) Rx(r) for one triple (scalar maths: this runs inside every factor call)."""
    cr, sr = math.cos(rpy[0]), math.sin(rpy[0])
    cp, sp = math.cos(rpy[1]), math.sin(rpy[1])
    cy, sy = math.cos(rpy[2]), math.sin(rpy[2])
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def _rpy_matrix_derivatives(rpy: Array) -> Array:
    """(3, 3, 3): d R / d roll, d R / d pitch, d R / d yaw of Rz(y) Ry(p) Rx(r)."""
    cr, sr = math.cos(rpy[0]), math.sin(rpy[0])
    cp, sp = math.cos(rpy[1]), math.sin(rpy[1])
    cy, sy = math.cos(rpy[2]), math.sin(rpy[2])
    d_roll = [[0.0, cy * sp * cr + sy * sr, -cy * sp * sr + sy * cr],
              [0.0, sy * sp * cr - cy * sr, -sy * sp * sr - cy * cr],
              [0.0, cp * cr, -cp * sr]]
    d_pitch = [[-cy * sp, cy * cp * sr, cy * cp * cr],
               [-sy * sp, sy * cp * sr, sy * cp * cr],
               [-cp, -sp * sr, -sp * cr]]
    d_yaw = [[-sy * cp, -sy * sp * sr - cy * cr, -sy * sp * cr + cy * sr],
             [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
             [0.0, 0.0, 0.0]]
    return np.array([d_roll, d_pitch, d_yaw])


def _ranks(group: NDArray[np.int64], value: NDArray[np.int64], size: int
           ) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64],
                      NDArray[np.int64], int]:
    """Slots of (group, value) pairs: the rank of each value among its group's distinct values.

    Returns the slot of every pair; per distinct pair its group, value and slot; and the most
    slots of any group (values below ``size``).
    """
    uniq, inverse = np.unique(group * size + value, return_inverse=True)
    u_group = uniq // size
    first = np.r_[0, np.flatnonzero(np.diff(u_group)) + 1]
    rank = np.arange(len(uniq)) - np.repeat(first, np.diff(np.r_[first, len(uniq)]))
    return rank[inverse.ravel()], u_group, uniq % size, rank, int(rank.max()) + 1


def _gather(runs: list[RunGeometry], bounds: NDArray[np.int64], point_index: NDArray[np.int64],
            get) -> Array:
    """``get(run, shots)`` of every run's shots in ``point_index[bounds[r]:bounds[r + 1]]``,
    filled into one array (one run's part at a time: no list of parts beside the result)."""
    out = None
    for r, run in enumerate(runs):
        if bounds[r + 1] == bounds[r]:
            continue
        part = get(run, point_index[bounds[r]:bounds[r + 1]])
        if out is None:
            out = np.empty((bounds[-1],) + part.shape[1:], part.dtype)
        out[bounds[r]:bounds[r + 1]] = part
    return out


def _patch_sums(runs: list[RunGeometry], patch_run: NDArray[np.int64],
                patch_count: NDArray[np.int64], point_index: NDArray[np.int64]
                ) -> tuple[Array, Array, Array, Array, NDArray[np.int64], NDArray[np.int64],
                           NDArray[np.int64]]:
    """Per patch and node slot the sums of w R_nav (x) u (S, 3, 3, 3), w R_nav (S, 3, 3) and w
    (S,), per patch the sum of p_nav (U, 3); each patch's first node, slot count and first slot.

    Its own function so that the per-point arrays are gone before the per-correspondence ones
    are made (the larger half of pair_sums' peak).
    """
    U = len(patch_run)
    starts = np.r_[0, np.cumsum(patch_count)]
    patch_of = np.repeat(np.arange(U), patch_count)
    bounds = np.searchsorted(patch_run[patch_of], np.arange(len(runs) + 1))
    seg = _gather(runs, bounds, point_index, lambda run, i: run.seg[i])
    alpha = _gather(runs, bounds, point_index, lambda run, i: run.alpha[i])
    R_nav = _gather(runs, bounds, point_index, lambda run, i: run.R_nav[i])
    u = _gather(runs, bounds, point_index, lambda run, i: run.u_at(i))

    # Per patch: node slots from its first node on; each point feeds slots seg and seg + 1.
    seg_min = np.minimum.reduceat(seg, starts[:-1])
    n_slots = np.maximum.reduceat(seg, starts[:-1]) - seg_min + 2
    first_slot = np.r_[0, np.cumsum(n_slots)[:-1]]  # patch p's slots: first_slot[p] + j
    key = first_slot[patch_of] + seg - seg_min[patch_of]
    Tp, bp, Wp = _slot_sums(key, alpha, R_nav, u, int(n_slots.sum()))
    rates = _rate_sums(runs, bounds, point_index, patch_of, U, R_nav, u)
    del R_nav, u
    p_nav = _gather(runs, bounds, point_index, lambda run, i: run.p_nav_at(i))
    pn = np.stack([np.bincount(patch_of, p_nav[:, k], U) for k in range(3)], -1)
    return Tp, bp, Wp, pn, seg_min, n_slots, first_slot, rates


# Points summed at a time into the slots: a chunk's 37 products a point (1.2 MB) stay in the
# processor's cache. On the demo's 475 k pair points: 66 ms at 4 k, 97 ms at 64 k.
_SLOT_CHUNK = 1 << 12


def _slot_sums(key: NDArray[np.int64], alpha: Array, R_nav: Array, u: Array, size: int
               ) -> tuple[Array, Array, Array]:
    """Per slot the sums of w R_nav (x) u (size, 3, 3, 3), w R_nav (size, 3, 3) and w (size,),
    where point i weighs 1 - alpha_i into slot key_i and alpha_i into key_i + 1.

    The 37 products of the points are 37 rows, and the points of a slot one run of columns
    (the keys are sorted: a patch's points come in time order): one contiguous sum per run
    (``np.add.reduceat``) instead of two scattered sums per product (np.bincount): the demo's
    pair sums 0.45 -> 0.27 s.
    """
    order = None if np.all(key[1:] >= key[:-1]) else np.argsort(key, kind="stable")
    sums = np.zeros((size, 37))
    for start in range(0, len(key), _SLOT_CHUNK):
        part = slice(start, min(start + _SLOT_CHUNK, len(key)))
        if order is not None:
            part = order[part]
        k, w1 = key[part], alpha[part]
        R = R_nav[part].reshape(-1, 9).T.astype(np.float64)  # (9, n)
        rows = np.empty((37, len(k)))
        np.multiply(R[:, None, :], u[part].T[None, :, :], out=rows[:27].reshape(9, 3, -1))
        rows[27:36] = R
        rows[36] = 1.0
        first = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
        slot = k[first]  # distinct within the chunk
        whole = np.add.reduceat(rows, first, axis=1)
        rows *= w1
        moved = np.add.reduceat(rows, first, axis=1)  # the share of slot key + 1
        whole -= moved
        sums[slot] += whole.T
        sums[slot + 1] += moved.T
    return (sums[:, :27].reshape(size, 3, 3, 3), sums[:, 27:36].reshape(size, 3, 3),
            sums[:, 36].copy())


def _rate_sums(runs: list[RunGeometry], bounds: NDArray[np.int64], point_index: NDArray[np.int64],
               patch_of: NDArray[np.int64], U: int, R_nav: Array, u: Array
               ) -> tuple[Array, Array, Array] | None:
    """Per patch the sums of v (U, 3), [w]x R_nav (x) u (U, 3, 3, 3) and [w]x R_nav (U, 3, 3)
    over its points (see :class:`PairSums`); None when no run carries the navigation's rates
    (a run without them adds zeros)."""
    if all(run.v_nav is None for run in runs):
        return None

    def rate(name: str):
        def get(run: RunGeometry, i: NDArray[np.int64]) -> Array:
            a = getattr(run, name)
            return np.zeros((len(i), 3)) if a is None else a[i].astype(np.float64)
        return get

    v = _gather(runs, bounds, point_index, rate("v_nav"))
    w = _gather(runs, bounds, point_index, rate("w_nav"))
    WR = np.empty(R_nav.shape)
    for k in range(3):  # column k of [w]x R_nav is w x (column k of R_nav)
        WR[:, :, k] = np.cross(w, R_nav[:, :, k])
    V = np.stack([np.bincount(patch_of, v[:, a], U) for a in range(3)], -1)
    Tw = np.empty((U, 3, 3, 3))
    bw = np.empty((U, 3, 3))
    for a in range(3):
        for k in range(3):
            bw[:, a, k] = np.bincount(patch_of, WR[:, a, k], U)
            for m in range(3):
                Tw[:, a, k, m] = np.bincount(patch_of, WR[:, a, k] * u[:, m], U)
    return V, Tw, bw


def pair_sums(runs: list[RunGeometry], run_node_offset: NDArray[np.int64],
              patch_run: NDArray[np.int64], patch_count: NDArray[np.int64],
              point_index: NDArray[np.int64], side_a: NDArray[np.int64],
              side_b: NDArray[np.int64], normal: Array, reference: bool = False) -> PairSums:
    """Form the sums of all correspondences at once, each patch's points summed once.

    U patches, sorted by run: ``patch_run`` (U,) their runs, ``patch_count`` (U,) their
    points, ``point_index`` the shot indices of every patch's points, patch after patch.
    ``run_node_offset[r]`` is the global index of run r's first node (of its node group).
    Correspondence c joins patch ``side_a[c]`` (coefficient -1/n_A) and ``side_b[c]``
    (+1/n_B) along ``normal`` (M, 3). A patch seen by several correspondences is summed once:
    per patch and node the sums of w R_nav (x) u, w R_nav, w and p_nav over its points (w the
    interpolation weight of the node), then per correspondence their signed, scaled sum, crossed
    with its normal as the rows use it (TX). ``reference`` keeps the patch sums that rebuild a
    correspondence's own (:meth:`PairSums.factor`, for the per-correspondence factor).
    """
    M = len(normal)
    Tp, bp, Wp, pn, seg_min, n_slots, first_slot, rates = _patch_sums(
        runs, patch_run, patch_count, point_index)

    # Per correspondence: both patches' node entries, ranked into the correspondence's slots.
    sides = []
    for side, sign in ((side_a, -1.0), (side_b, 1.0)):
        n = n_slots[side]
        c = np.repeat(np.arange(M), n)
        j = np.arange(len(c)) - np.repeat(np.cumsum(n) - n, n)
        patch = side[c]
        node = run_node_offset[patch_run[patch]] + seg_min[patch] + j
        sides.append((c, first_slot[patch] + j, node, sign / patch_count[side]))
    n_nodes = int(max(s[2].max() for s in sides)) + 1
    slot, u_corr, u_node, u_rank, J = _ranks(np.concatenate([sides[0][0], sides[1][0]]),
                                     np.concatenate([sides[0][2], sides[1][2]]), n_nodes + 1)
    nodes = np.full((M, J), -1, np.int64)
    nodes[u_corr, u_rank] = u_node
    scanner_of_run = np.array([run.scanner for run in runs], np.int64)
    sc_a, sc_b = scanner_of_run[patch_run[side_a]], scanner_of_run[patch_run[side_b]]
    S = 1 if np.all(sc_a == sc_b) else 2
    scanners = np.full((M, S), -1, np.int64)
    scanners[:, 0] = np.minimum(sc_a, sc_b)
    if S == 2:
        scanners[:, 1] = np.where(sc_a != sc_b, np.maximum(sc_a, sc_b), -1)
    scanner_slot = [(sc_a > sc_b).astype(np.int64), (sc_b > sc_a).astype(np.int64)]

    # TX (M, S, J, 3, 12): per side its entries' [Tp, bp] scaled and crossed with the normal,
    # (T x m)[a] = T[b] m_c - T[c] m_b for (a, b, c) cyclic, added into their slots.
    Tpb = np.concatenate([Tp.reshape(-1, 3, 9), bp], axis=-1)  # (slots of all patches, 3, 12)
    TX = np.zeros((M, S, J, 3, 12))
    W = np.zeros((M, J))
    n_a = len(sides[0][0])
    kept = []
    for h, (c, flat, _, coef) in enumerate(sides):
        sl = slot[:n_a] if h == 0 else slot[n_a:]
        ss = scanner_slot[h][c]
        T = Tpb[flat] * coef[c][:, None, None]
        mc = normal[c]
        X = np.empty_like(T)
        for a, b, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
            np.multiply(T[:, b], mc[:, k, None], out=X[:, a])
            X[:, a] -= T[:, k] * mc[:, b, None]
        del T
        TX[c, ss, sl] += X  # slots are distinct within one side of a correspondence
        del X
        W[c, sl] += coef[c] * Wp[flat]
        if reference:
            start = np.r_[0, np.cumsum(np.bincount(c, minlength=M))]
            kept.append((start, flat, sl, coef, scanner_slot[h]))
    coef_a, coef_b = sides[0][3], sides[1][3]
    # T0, b0: every slot's sums together, i.e. each patch's over all its points
    Tpatch, bpatch = (np.add.reduceat(x, first_slot, axis=0) for x in (Tp, bp))
    T0 = np.zeros((M, S, 3, 3, 3))
    b0 = np.zeros((M, S, 3, 3))
    rows = np.arange(M)
    for h, (side, coef) in enumerate(((side_a, coef_a), (side_b, coef_b))):
        T0[rows, scanner_slot[h]] += coef[:, None, None, None] * Tpatch[side]
        b0[rows, scanner_slot[h]] += coef[:, None, None] * bpatch[side]
    p0 = np.einsum("ma,ma->m", coef_a[:, None] * pn[side_a] + coef_b[:, None] * pn[side_b], normal)
    per_slot = (None,) * 3
    if rates is not None:  # per correspondence and scanner slot: both patches, signed, scaled
        per_slot = tuple(np.zeros((M, S) + part.shape[1:]) for part in rates)
        for h, (side, coef) in enumerate(((side_a, coef_a), (side_b, coef_b))):
            for out, part in zip(per_slot, rates):
                out[rows, scanner_slot[h]] += coef.reshape((M,) + (1,) * (part.ndim - 1)) \
                    * part[side]
    return PairSums(p0, normal, W, T0, b0, TX.reshape(M, S, 3 * J, 12), nodes, scanners,
                    *per_slot, reference=PatchSlotSums(Tp, bp, tuple(kept)) if reference
                    else None)


@dataclass
class FactorKeys:
    """Which of a factor's quantities are variables (a gtsam key) and which are held constant."""

    node_keys: list[int] | None  # None: trajectory held as given
    node_values: Array  # (J, 6) constants when node_keys is None
    rpy_keys: list[int | None]  # per scanner slot; None: boresight held
    rpy_values: Array  # (S, 3)
    lever_keys: list[int | None]
    lever_values: Array  # (S, 3)
    offset_keys: list[int | None] | None = None  # per scanner; None: clock offsets held
    offset_values: Array | None = None  # (S,) the held changes of the clock offsets

    def ordered(self) -> list[int]:
        keys = list(self.node_keys or [])
        keys += [k for k in self.rpy_keys if k is not None]
        keys += [k for k in self.lever_keys if k is not None]
        keys += [k for k in self.offset_keys or [] if k is not None]
        return keys


def make_custom_factor(data: PairFactorData, keys: FactorKeys, noise: gtsam.noiseModel.Base
                       ) -> gtsam.CustomFactor:
    """A gtsam.CustomFactor for one correspondence, Jacobians in the order of ``keys.ordered()``.
    The reference of the block factors, without the clock offset (a variable only there)."""
    if any(k is not None for k in keys.offset_keys or []):
        raise ValueError("the per-correspondence reference factor has no clock offset: "
                         "[solver] factor_core = \"blocks\" estimates it")
    ordered = keys.ordered()
    rpy_var = [(s, k) for s, k in enumerate(keys.rpy_keys) if k is not None]
    lever_var = [(s, k) for s, k in enumerate(keys.lever_keys) if k is not None]

    def error(_: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None
              ) -> np.ndarray:
        nodes = (keys.node_values if keys.node_keys is None
                 else np.stack([values.atVector(k) for k in keys.node_keys]))
        rpy = keys.rpy_values
        if rpy_var:
            rpy = rpy.copy()
            for s, k in rpy_var:
                rpy[s] = values.atVector(k)
        lever = keys.lever_values
        if lever_var:
            lever = lever.copy()
            for s, k in lever_var:
                lever[s] = values.atVector(k)
        r, J_nodes, J_rpy, J_lever = data.evaluate(nodes, rpy, lever, jacobians=H is not None)
        if H is not None:
            i = 0
            if keys.node_keys is not None:
                for j in range(len(keys.node_keys)):
                    H[i] = J_nodes[j][None, :]
                    i += 1
            for s, _k in rpy_var:
                H[i] = J_rpy[s][None, :]
                i += 1
            for s, _k in lever_var:
                H[i] = J_lever[s][None, :]
                i += 1
        return np.array([r])

    return gtsam.CustomFactor(noise, ordered, error)


def make_block_factor(sums: PairSums, keys: FactorKeys, sigmas: Array) -> gtsam.CustomFactor:
    """One gtsam.CustomFactor for a block of correspondences: a stacked residual (B,).

    ``sums.nodes`` index the block's own nodes (``keys.node_keys``, or the rows of
    ``keys.node_values`` when the trajectory is held); ``sums.scanners`` and the rpy and lever
    lists of ``keys`` are per scanner of the whole problem (None: held, or not in the block).
    ``sigmas`` (B,) are the rows' sigmas, robust weights folded in. One Python call per block and
    linearisation, the Jacobians from :meth:`PairSums.rows`, in the order of ``keys.ordered()``.
    """
    ordered = keys.ordered()
    rpy_var = [(s, k) for s, k in enumerate(keys.rpy_keys) if k is not None]
    lever_var = [(s, k) for s, k in enumerate(keys.lever_keys) if k is not None]
    offset_var = [(s, k) for s, k in enumerate(keys.offset_keys or []) if k is not None]
    on_scanner = {s: (sums.scanners == s).astype(np.float64)
                  for s, _ in rpy_var + lever_var + offset_var}
    rows, slots = np.nonzero(sums.nodes >= 0)
    local = sums.nodes[rows, slots]
    n_keys = len(keys.node_keys) if keys.node_keys is not None else 0

    def error(_: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None
              ) -> np.ndarray:
        nodes = (keys.node_values if keys.node_keys is None
                 else np.stack([values.atVector(k) for k in keys.node_keys]))
        rpy = keys.rpy_values.copy()
        for s, k in rpy_var:
            rpy[s] = values.atVector(k)
        lever = keys.lever_values.copy()
        for s, k in lever_var:
            lever[s] = values.atVector(k)
        offset = None if keys.offset_values is None else keys.offset_values.copy()
        for s, k in offset_var:
            offset[s] = values.atVector(k)[0]
        r, J_nodes, J_rpy, J_lever, J_offset = sums.rows(nodes, rpy, lever,
                                                         jacobians=H is not None, offset=offset)
        if H is not None:
            i = 0
            if n_keys:
                per_key = np.zeros((n_keys, len(r), 6))
                per_key[local, rows] = J_nodes[rows, slots]
                for j in range(n_keys):
                    H[i] = per_key[j]
                    i += 1
            for s, _k in rpy_var:
                H[i] = np.einsum("bs,bsq->bq", on_scanner[s], J_rpy)
                i += 1
            for s, _k in lever_var:
                H[i] = np.einsum("bs,bsq->bq", on_scanner[s], J_lever)
                i += 1
            for s, _k in offset_var:
                H[i] = np.einsum("bs,bs->b", on_scanner[s], J_offset)[:, None]
                i += 1
        return r

    return gtsam.CustomFactor(gtsam.noiseModel.Diagonal.Sigmas(sigmas), ordered, error)


def robust_weights(u: Array, kernel: str, k: float) -> Array:
    """IRLS weights of whitened residuals u for the Huber or Cauchy kernel of width k (gtsam's)."""
    a = np.abs(u)
    if kernel == "huber":
        return np.where(a <= k, 1.0, k / np.maximum(a, 1e-300))
    if kernel == "cauchy":
        return 1.0 / (1.0 + (a / k) ** 2)
    return np.ones_like(a)

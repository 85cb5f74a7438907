"""The real-time iteration's equality QP (every inequality dropped, the slacks at zero)
solved by a Riccati recursion over the stages.

The QP's Hessian is constant and block-diagonal per stage (eq. 2 couples z_k = [x_k,
u_{k-1}] and u_k only), and its dynamics rows read z_{k+1} = A_k z_k + B_k u_k + c_k. The
recursion (backward: cost-to-go and feedback gains; forward: the rollout) is exact: no
regularisation, and the dynamics hold by construction. One casadi Function of the stage
matrices serves every slot variant (obstacle rows do not enter it); each variant's
linearisation emits that Function's input and the data that checks the dropped
inequalities (``gather_outputs``), and ``RiccatiGather`` runs the two.

Limits: the structure is read from the Jacobian's sparsity (``gather``) and the Hessian's
values (``riccati_function``) and refused with a ValueError when it is not the one the
recursion assumes; that the next-state blocks are the identity is checked on one
linearisation's values (``RiccatiGather.check_identity``), not on every solve.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import casadi as ca
import numpy as np

from planner.backends.base import Buffered
from planner.model import NU
from planner.problem import NZ, Layout

RICCATI_NAME = "rti_riccati"


@dataclass(frozen=True)
class StagePattern:
    """Where A_k and B_k sit in the Jacobian (the same for every stage and variant):
    (row, column) within the stage's dynamics rows of each structural nonzero."""

    a_rc: tuple[tuple[int, int], ...]
    b_rc: tuple[tuple[int, int], ...]


def _stage_cols(lay: Layout) -> tuple[list[list[int]], list[list[int]], list[int]]:
    z = [list(range(lay.z_idx(k), lay.z_idx(k) + NZ)) for k in range(lay.n + 1)]
    u = [list(range(lay.w_idx(k), lay.w_idx(k) + NU)) for k in range(lay.n)]
    s = [lay.w_idx(k) + NU for k in range(lay.n)]
    return z, u, s


def stage_pattern(lay: Layout, a_sp: ca.Sparsity) -> StagePattern:
    """The A_k / B_k pattern of a Jacobian sparsity (ValueError when the stages differ)."""
    rows, cols = (np.asarray(i) for i in a_sp.get_triplet())
    z, u, _ = _stage_cols(lay)
    per = lay.ng_stage + NZ
    found: set[tuple[tuple, tuple]] = set()
    for k in range(lay.n):
        in_rows = (rows >= k * per) & (rows < k * per + NZ)
        r, c = rows[in_rows] - k * per, cols[in_rows]
        a = tuple(sorted((int(i), int(j - z[k][0])) for i, j in zip(r, c, strict=True)
                         if z[k][0] <= j < z[k][0] + NZ))
        b = tuple(sorted((int(i), int(j - u[k][0])) for i, j in zip(r, c, strict=True)
                         if u[k][0] <= j < u[k][0] + NU))
        found.add((a, b))
    if len(found) != 1:
        raise ValueError("riccati: the stages' dynamics differ in structure")
    a, b = found.pop()
    return StagePattern(a, b)


def riccati_function(lay: Layout, pattern: StagePattern, hess: np.ndarray) -> ca.Function:
    """data -> zu: the equality QP's solution; data is [a, b, c, q, r, dz0] (one vector,
    so a caller gathers it with one take).

    a, b: the Jacobian's nonzeros of -A_k, -B_k (pattern order, stage after stage), c the
    dynamics rows' right-hand sides, q, r the cost gradient on z_k and u_k, dz0 the fixed
    first state; zu is [dz_0 .. dz_N, du_0 .. du_{N-1}]. ``hess`` is the QP's (dense,
    constant) Hessian; ValueError unless it is block-diagonal per stage.
    """
    n = lay.n
    z, u, s = _stage_cols(lay)
    blocks = [z[k] + u[k] + [s[k]] for k in range(n)] + [z[n]]
    mask = np.zeros_like(hess, dtype=bool)
    for blk in blocks:
        mask[np.ix_(blk, blk)] = True
    slack_cross = max((np.abs(np.delete(hess[sk], sk)).max() for sk in s), default=0.0)
    if np.abs(hess[~mask]).max(initial=0.0) > 0.0 or slack_cross > 0.0:
        raise ValueError("riccati: the Hessian is not block-diagonal per stage")
    na, nb = len(pattern.a_rc), len(pattern.b_rc)
    a_s = ca.SX.sym("a", na * n)
    b_s = ca.SX.sym("b", nb * n)
    c_s = ca.SX.sym("c", NZ * n)
    q_s = ca.SX.sym("q", NZ * (n + 1))
    r_s = ca.SX.sym("r", NU * n)
    dz0 = ca.SX.sym("dz0", NZ)
    mats = []
    for k in range(n):
        a_k, b_k = ca.SX.zeros(NZ, NZ), ca.SX.zeros(NZ, NU)
        for i, (row, col) in enumerate(pattern.a_rc):
            a_k[row, col] = -a_s[k * na + i]
        for i, (row, col) in enumerate(pattern.b_rc):
            b_k[row, col] = -b_s[k * nb + i]
        mats.append((a_k, b_k, c_s[k * NZ:(k + 1) * NZ]))
    p_mat = ca.DM(hess[np.ix_(z[n], z[n])])
    p_vec = q_s[n * NZ:]
    gains = [None] * n
    for k in range(n - 1, -1, -1):
        a_k, b_k, c_k = mats[k]
        q_zz = ca.DM(hess[np.ix_(z[k], z[k])])
        h_uz = ca.DM(hess[np.ix_(u[k], z[k])])
        h_uu = ca.DM(hess[np.ix_(u[k], u[k])])
        pa, pb = ca.mtimes(p_mat, a_k), ca.mtimes(p_mat, b_k)
        g_uu = h_uu + ca.mtimes(b_k.T, pb)
        g_uz = h_uz + ca.mtimes(b_k.T, pa)
        pc = ca.mtimes(p_mat, c_k) + p_vec
        g_u = r_s[k * NU:(k + 1) * NU] + ca.mtimes(b_k.T, pc)
        inv = ca.inv(g_uu)
        gain, ff = -ca.mtimes(inv, g_uz), -ca.mtimes(inv, g_u)
        gains[k] = (gain, ff)
        p_mat = q_zz + ca.mtimes(a_k.T, pa) + ca.mtimes(g_uz.T, gain)
        p_mat = 0.5 * (p_mat + p_mat.T)
        p_vec = q_s[k * NZ:(k + 1) * NZ] + ca.mtimes(a_k.T, pc) + ca.mtimes(g_uz.T, ff)
    dz, zs, us = dz0, [dz0], []
    for k in range(n):
        a_k, b_k, c_k = mats[k]
        gain, ff = gains[k]
        du = ca.mtimes(gain, dz) + ff
        dz = ca.mtimes(a_k, dz) + ca.mtimes(b_k, du) + c_k
        zs.append(dz)
        us.append(du)
    data = ca.vertcat(a_s, b_s, c_s, q_s, r_s, dz0)
    return ca.Function(RICCATI_NAME, [data], [ca.vertcat(*zs, *us)], ["data"], ["zu"])


@dataclass(frozen=True)
class Gather:
    """Index arrays of one variant: ``ric`` picks the Riccati's input from [a, lba, g,
    lbx] and ``chk`` the check's data from [a, lba, uba, lbx, ubx] (the linearisation's
    outputs; a is the Jacobian's nonzeros); ``rows``/``cols`` are the checked rows'
    entries (row within the checked rows, variable), ``zu``/``u``/``slacks`` variable
    indices of the solution's parts. ``n_chk_a``: the checked rows' Jacobian entries,
    ``n_rows``: the checked rows, ``n_u``: the inputs; ``next_diag``: positions in the
    Jacobian's nonzeros of the next-state blocks' diagonals."""

    ric: np.ndarray
    chk: np.ndarray
    rows: np.ndarray
    cols: np.ndarray
    zu: np.ndarray
    u: np.ndarray
    slacks: np.ndarray
    n_chk_a: int
    n_rows: int
    n_u: int
    next_diag: np.ndarray


def gather(lay: Layout, a_sp: ca.Sparsity, ineq: np.ndarray) -> Gather:
    """The gathers of a variant's Jacobian sparsity, ``ineq`` its rate and obstacle rows.

    ValueError unless the dynamics have the structure the recursion assumes: per stage
    A_k on z_k and B_k on u_k (the same pattern every stage), the next state's diagonal,
    no slack and nothing else; that the diagonal is 1 is checked on values
    (``RiccatiGather.check_identity``).
    """
    pattern = stage_pattern(lay, a_sp)
    rows, cols = (np.asarray(i) for i in a_sp.get_triplet())
    nnz, nc, nv = a_sp.nnz(), a_sp.size1(), a_sp.size2()
    pos = {(int(r), int(c)): i for i, (r, c) in enumerate(zip(rows, cols, strict=True))}
    z, u, s = _stage_cols(lay)
    per = lay.ng_stage + NZ
    n = lay.n
    dyn = [k * per + i for k in range(n) for i in range(NZ)]
    in_dyn = np.isin(rows, dyn)
    if np.isin(cols[in_dyn], s).any():
        raise ValueError("riccati: a slack enters the dynamics")
    try:
        next_diag = np.array([pos[(k * per + i, z[k + 1][i])] for k in range(n)
                              for i in range(NZ)], dtype=np.intp)
    except KeyError:
        raise ValueError("riccati: a next-state block is not diagonal") from None
    if int(in_dyn.sum()) != n * (len(pattern.a_rc) + len(pattern.b_rc) + NZ):
        raise ValueError("riccati: a dynamics row reaches beyond its stage")
    iq = [c for zk in z for c in zk]
    ir = [c for uk in u for c in uk]
    ia = [pos[(k * per + r, z[k][0] + c)] for k in range(n) for r, c in pattern.a_rc]
    ib = [pos[(k * per + r, u[k][0] + c)] for k in range(n) for r, c in pattern.b_rc]
    o_lba = nnz
    o_g = o_lba + nc
    ric = np.array([*ia, *ib, *(o_lba + np.array(dyn)), *(o_g + np.array(iq + ir)),
                    *(o_g + nv + np.array(z[0]))], dtype=np.intp)
    ineq = np.asarray(ineq, dtype=np.intp)
    sel = np.flatnonzero(np.isin(rows, ineq))
    o_uba, o_lbx = nnz + nc, nnz + 2 * nc
    o_ubx = o_lbx + nv
    chk = np.concatenate([sel, nnz + ineq, o_uba + ineq, o_lbx + np.array(ir),
                          o_ubx + np.array(ir)]).astype(np.intp)
    return Gather(ric=ric, chk=chk, rows=np.searchsorted(ineq, rows[sel]), cols=cols[sel],
                  zu=np.array(iq + ir, dtype=np.intp), u=np.array(ir, dtype=np.intp),
                  slacks=np.array(s, dtype=np.intp), n_chk_a=sel.size, n_rows=ineq.size,
                  n_u=len(ir), next_diag=next_diag)


def gather_outputs(ga: Gather, a_nz: ca.SX, grad: ca.SX, lba: ca.SX, uba: ca.SX, lbx: ca.SX,
                   ubx: ca.SX) -> tuple[ca.SX, ca.SX]:
    """The linearisation's two extra outputs: the Riccati's input and the check's data."""
    ric = ca.vertcat(a_nz, lba, grad, lbx)[ga.ric.tolist()]
    chk = ca.vertcat(a_nz, lba, uba, lbx, ubx)[ga.chk.tolist()]
    return ric, chk


def check_function(ga: Gather, n_var: int, name: str) -> ca.Function:
    """(zu, chk, lbx) -> (dv, viol) of one variant: the recursion's solution placed in the
    QP's variables (each slack's step its lower bound, which holds the slack at zero) and
    the largest violation of the dropped inequalities (rate and obstacle rows, input
    bounds). The maximum is casadi's fmax, which skips a NaN: the caller checks that dv
    is finite."""
    zu = ca.SX.sym("zu", ga.zu.size)
    chk = ca.SX.sym("chk", ga.chk.size)
    lbx = ca.SX.sym("lbx", n_var)
    dv = [ca.SX(0.0)] * n_var
    for i, j in enumerate(ga.zu.tolist()):
        dv[j] = zu[i]
    for j in ga.slacks.tolist():
        dv[j] = lbx[j]
    ai = [ca.SX(0.0)] * ga.n_rows
    for e, (r, c) in enumerate(zip(ga.rows.tolist(), ga.cols.tolist(), strict=True)):
        ai[r] = ai[r] + chk[e] * dv[c]
    ends = np.cumsum([ga.n_chk_a, ga.n_rows, ga.n_rows, ga.n_u, ga.n_u]).tolist()
    lo, hi, ulo, uhi = (chk[a:b] for a, b in itertools.pairwise(ends))
    a_v, du = ca.vertcat(*ai), ca.vertcat(*(dv[j] for j in ga.u.tolist()))
    viol = ca.mmax(ca.vertcat(lo - a_v, a_v - hi, ulo - du, du - uhi))
    return ca.Function(name, [zu, chk, lbx], [ca.densify(ca.vertcat(*dv)), viol],
                       ["zu", "chk", "lbx"], ["dv", "viol"])


class RiccatiGather:
    """One variant's use of the shared Riccati Function on its linearisation's outputs
    (g, a, lba, uba, lbx, ubx, ric, chk: see ``gather_outputs``) and of its own
    ``check_function``; ``solve`` returns (dv, viol, res) like the active-set fast path
    (dv and viol are the check's output buffers, overwritten by the next solve). viol
    checks the dropped inequalities (rate and obstacle rows, input bounds); the dynamics
    hold by construction (res 0) given the structure ``gather`` checks and
    ``check_identity``.
    """

    def __init__(self, f: ca.Function, ga: Gather, lin_outs: list[np.ndarray],
                 check: ca.Function) -> None:
        self.ga = ga
        self._lin = lin_outs
        self.fn = Buffered(f, {0: lin_outs[6]})
        self.check = Buffered(check, {0: self.fn.outs[0], 1: lin_outs[7], 2: lin_outs[4]})
        self._res = np.zeros(1)

    def check_identity(self) -> None:
        """ValueError unless the linearisation's next-state blocks are the identity."""
        diag = self._lin[1][self.ga.next_diag]
        if not np.array_equal(diag, np.ones(diag.size)):
            raise ValueError("riccati: a next-state block is not the identity")

    def rebind(self, f: ca.Function) -> None:
        self.fn.rebind(f)

    def solve(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        self.fn()
        dv, viol = self.check()
        return dv, viol, self._res


RICCATI_OPT = "-Og"  # 7 s to compile, 32 us a solve (-O0: 4 s, 99 us; -O1: 8 s, 32 us; N = 40)


class SharedRiccati:
    """The Riccati Function of one configuration: from the disk cache (its compiled
    library, the interpreted Function deferred), else built now from a variant's
    Jacobian sparsity and Hessian and compiled in a child process; ``function`` is the
    one to use until ``finish()`` (True: it changed, rebind)."""

    def __init__(self, key: str, lay: Layout, a_sp: ca.Sparsity, hess: ca.DM, *,
                 compile_c: bool = True) -> None:
        """``compile_c`` False: interpreted (``PlannerConfig.rti_codegen_slots`` 0), about
        0.47 ms a solve instead of 0.03."""
        from planner.backends import codegen
        from planner.cache import BUILD_LOCK, Bundle, default_cache

        self._cache, self._key = default_cache(), key
        self._comp: codegen.Compilation | None = None
        self._store: Bundle | None = None
        compile_c = compile_c and codegen.compiler() is not None
        bundle = self._cache.load(key, defer={RICCATI_NAME})
        lib = None if bundle is None or not compile_c else bundle.blobs.get("lib")
        f = None if lib is None else codegen.load(RICCATI_NAME, lib)
        if f is None and bundle is not None and RICCATI_NAME in bundle.names():
            f = bundle.function(RICCATI_NAME)
            if compile_c:
                self._store = bundle  # stored again with the library, if it compiles
                self._comp = codegen.start(f, RICCATI_OPT)
        elif f is None:
            with BUILD_LOCK:
                f = riccati_function(lay, stage_pattern(lay, a_sp), np.array(ca.DM(hess)))
            self._store = Bundle({RICCATI_NAME: f})
            if compile_c:
                self._comp = codegen.start(f, RICCATI_OPT)
        self.function = f

    def finish(self) -> bool:
        """Wait for the compiler, if one runs; store what was built or compiled."""
        changed = False
        if self._comp is not None:
            g = self._comp.result()
            if self._comp.library is not None:
                assert self._store is not None
                self._store.blobs["lib"] = self._comp.library
            changed = g is not self.function
            self.function = g
            self._comp = None
        if self._store is not None:
            self._cache.store(self._key, self._store)
            self._store = None
        return changed

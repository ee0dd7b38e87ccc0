"""A warm-started active-set Newton solver for :class:`~planner.ocp.problem.PlateProblem`'s NLP
(:class:`ActiveSetNewton`): from the MPC's last solution, shifted, a semismooth Newton method on
the KKT conditions with a banded solve, accepted only when the KKT conditions hold; otherwise
the caller solves with IPOPT.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from planner.ocp.boundfunction import BoundFunction

# Converged when the dynamics' defects are below this (scaled ILT: 1e-7 of 1000 K = 0.1 mK)...
PRIMAL_TOL = 1e-7
# ... and the stationarity residual of the free variables below this (objective units per unit
# of a scaled variable; the objective is ~1 per layer at 1 % tracking error). IPOPT's own tol
# for the MPC is 1e-6 on the same quantity, scaled.
DUAL_TOL = 1e-6
_DELTAS = (0.0, 1e-4, 1e-2, 1.0)  # Hessian shifts tried until the KKT matrix's inertia fits a minimum
_HALVINGS = 6  # of a step that does not lower the merit function, before taking what is left of it
# The guess weighs a bound's distance against the multiplier estimate r / _PUSH_SCALE (the
# active-set method's constant c). With 1 a power at P_high (1 from P_low in scaled units)
# pushed down by r > 1 was taken as held at P_low; with 100 a power a hair above P_low with a
# small push was set free, overshot and took two more iterations on the MPC's windows
# (tests/test_newton.py, benchmarks/mpc.py).
_PUSH_SCALE = 10.0


@dataclass(frozen=True)
class NewtonResult:
    x: np.ndarray  # the scaled decisions, PlateProblem's order
    lam_g: np.ndarray  # the dynamics' multipliers (CasADi's sign: L = f + lam_g^T g)
    lam_x: np.ndarray  # the bounds' multipliers (CasADi's sign: > 0 at an upper bound, < 0 at a lower)
    f: float
    success: bool
    iterations: int
    status: str
    solve_s: float
    factorizations: int = 0  # banded LUs (more than the steps when the Hessian was shifted)
    halvings: int = 0  # steps halved by the merit backtracking


class ActiveSetNewton:
    """The solver for one built :class:`~planner.ocp.problem.PlateProblem`.

    The MPC (:mod:`planner.runtime.mpc`) solves nearly the same NLP at every layer: the window
    moved by one layer and the measured ILT changed a little. From the previous solution, shifted,
    an interior point (IPOPT) still needs several iterations, because it has to leave the bounds
    and come back along the central path, each mostly MUMPS' work on a KKT system that is only a
    band (docs/benchmarks.md, "The Newton method"). This solver does what an active-set method
    does near a solution:

    * **Semismooth Newton on the KKT conditions** (the primal-dual active-set method). With
      r = grad f + J^T lambda, a power or dwell in the lower half of its box is taken as held at
      its lower bound when z_i - lb_i < r_i / c, one in the upper half at its upper bound when
      ub_i - z_i < -r_i / c (c: ``_PUSH_SCALE``), else free (the states are always free: their bounds only keep them
      positive). A guess never jumps a variable across its box: a power at P_high pushed down
      hard enough was guessed at P_low, and from there, pushed up, at P_high again, round and
      round (tests/test_newton.py's pinned example); free, it moves by the Newton step instead.
      One Newton step solves the linearised conditions of that guess: free rows
      H dz + J^T lambda' = -grad f, held rows dz_i = bound_i - z_i, dynamics rows J dz = -g. With the solution's active set this is
      Newton's method on a smooth system; from a shifted solution the guess is right after a
      step or two.
    * **A banded solve.** The KKT matrix [[H, J^T], [J, 0]] of the multiple-shooting NLP couples
      only neighbouring layers, so with the unknowns sorted layer by layer
      (:meth:`~planner.ocp.problem.PlateProblem.stages`) it is a band of half-width 3 P + 1 for P
      parts; a held variable's row replaced by a unit row keeps the band. LAPACK's banded LU
      (``scipy.linalg.lapack.dgbsv``) solves it.
    * **The problem's own derivatives.** The gradient, constraint Jacobian and Lagrangian Hessian
      are PlateProblem's CasADi functions (the ones IPOPT is given), evaluated in one CasADi call
      per iteration that also forms the residuals, the next guess and the band's entries.
    * **Safeguards.** A step that does not lower the l1 merit f + nu |g|_1 is halved; the LU's
      determinant sign is checked against the inertia of a minimum, and the Hessian of the free
      variables shifted (as IPOPT does) when it is wrong; a free power or dwell that steps past a
      bound is put on it.

    A solution is accepted only when the KKT conditions hold to PRIMAL_TOL and DUAL_TOL with the
    guess unchanged and the states inside their bounds; otherwise the result says it failed and
    why, and the caller solves with IPOPT (:meth:`PlateProblem.solve` with ``newton=True``).
    """

    def __init__(self, problem, max_iter: int = 12):
        import casadi as ca

        fns = problem.derivative_functions()
        self.max_iter = max_iter
        n_x, n_g, n_p = problem.n_x, problem.n_g, problem.n_par
        self.n_x, self.n_g = n_x, n_g
        for name, fn, i in (("gradient", fns["grad_f"], 1), ("constraints", fns["jac_g"], 0)):
            if not fn.sparsity_out(i).is_dense():
                raise ValueError(f"ActiveSetNewton: the NLP's {name} must be dense")
        s_jac, s_hess = fns["jac_g"].sparsity_out(1), fns["hess_lag"].sparsity_out(0)
        jr, jc = (np.asarray(v) for v in s_jac.get_triplet())
        hr, hc = (np.asarray(v) for v in s_hess.get_triplet())
        if np.any(hr > hc):
            raise ValueError("ActiveSetNewton: the Hessian must be given as its upper triangle")
        off = hr != hc

        # One Newton iteration's numbers in one CasADi function of (z, p, lambda, lbx, ubx,
        # the last guess): the residuals, the new guess, and the linear system's entries with
        # the held variables' rows already replaced by unit rows (entries times "free"; the
        # unit diagonal is added in band storage), so Python only places them and solves.
        z, p, lam, lbx, ubx, lo0, hi0 = (ca.MX.sym(v, k) for v, k in (
            ("z", n_x), ("p", n_p), ("lam", n_g), ("lbx", n_x), ("ubx", n_x), ("lo0", n_x), ("hi0", n_x)))
        f, grad = fns["grad_f"](z, p)
        g, jac = fns["jac_g"](z, p)
        hess = fns["hess_lag"](z, p, 1.0, lam)
        r = grad + ca.mtimes(jac.T, lam)
        # Only the controls (powers, dwells: the variables before the states, one state per
        # constraint) are ever held: the states' bounds only keep them positive and are never
        # active at a solution; a state outside them fails the solve (below).
        control = ca.DM(np.r_[np.ones(n_x - n_g), np.zeros(n_g)])
        nearer_lo = z - lbx <= ubx - z  # a guess holds a variable only at the bound on its side
        lo = ca.logic_or(lbx >= ubx, ca.logic_and(ca.logic_and(control, nearer_lo), z - lbx < r / _PUSH_SCALE))
        hi = ca.logic_and(ca.logic_and(ca.logic_not(lo), ca.logic_and(control, ca.logic_not(nearer_lo))),
                          ubx - z < -r / _PUSH_SCALE)
        free = 1 - lo - hi
        h_nz = ca.sparsity_cast(hess, ca.Sparsity.dense(s_hess.nnz(), 1))
        j_nz = ca.sparsity_cast(jac, ca.Sparsity.dense(s_jac.nnz(), 1))
        h_src = np.concatenate([np.arange(len(hr)), np.nonzero(off)[0]])
        h_row = np.concatenate([hr, hc[off]])  # the variable whose stationarity row holds the entry
        vals = ca.vertcat(h_nz[h_src.tolist()] * free[h_row.tolist()], j_nz, j_nz * free[jc.tolist()])
        rhs_x = free * -grad + lo * (lbx - z) + hi * (ubx - z)
        changed = ca.sum1(ca.fabs(lo - lo0) + ca.fabs(hi - hi0))
        resid = ca.vertcat(f, ca.norm_inf(g), ca.norm_inf(free * r), changed, ca.norm_1(g))
        fn = ca.Function("newton_iteration", [z, p, lam, lbx, ubx, lo0, hi0],
                         [resid, lo, hi, vals, rhs_x, -g, r])
        self.z, self.nlp_par, self.lam, self.lbx, self.ubx, self.held_lo, self.held_hi = (np.zeros(k) for k in (
            n_x, n_p, n_g, n_x, n_x, n_x, n_x))
        self._step = BoundFunction(fn, [self.z, self.nlp_par, self.lam, self.lbx, self.ubx, self.held_lo, self.held_hi])

        # The KKT matrix's entries in the order of `vals`: the Hessian's upper triangle and its
        # mirror, J below and J^T to the right; unknowns [dz (n_x), lambda (n_g)].
        rows = np.concatenate([h_row, n_x + jr, jc])
        cols = np.concatenate([np.concatenate([hc, hr[off]]), jc, n_x + jr])
        n = n_x + n_g
        stage, place = problem.stages()  # unknowns: variables, then one multiplier per constraint
        order = np.lexsort((place, stage))
        rank = np.empty(n, dtype=np.int64)
        rank[order] = np.arange(n)
        rr, cc = rank[rows], rank[cols]
        self.lower, self.upper = int(np.max(rr - cc, initial=0)), int(np.max(cc - rr, initial=0))
        self.n = n
        # LAPACK's band storage for gbsv: entry (r, c) at ab[lower + upper + r - c, c], with
        # `lower` rows on top for the pivoting; Fortran order, addressed by flat positions.
        n_rows = 2 * self.lower + self.upper + 1
        top = self.lower + self.upper
        self._pos = (top + rr - cc) + cc * n_rows
        self._diag_pos = top + rank[:n_x] * n_rows
        self._rank_x, self._rank_g = rank[:n_x], rank[n_x:]
        self._ab = np.zeros((n_rows, n), order="F")
        self._flat = self._ab.reshape(-1, order="F")
        self._rhs = np.zeros(n)
        self._piv_id = np.arange(n)  # gbsv's pivots (scipy gives them from 0) where no row was swapped
        if not np.shares_memory(self._flat, self._ab):
            raise AssertionError("band storage view")

    def _factor_and_solve(self, vals, lo, hi, rhs):
        """The Newton step of the reduced KKT system (band values ``vals``, held rows ``lo``/``hi``
        as unit rows): (step, LAPACK info, whether its inertia is a minimum's, factorizations)."""
        from scipy.linalg.lapack import dgbsv

        # det = (-1)^(row swaps) prod diag(U) is the reduced KKT matrix's (a held row is a unit
        # row); at a minimum its inertia is (free, n_g, 0), so its sign is (-1)^n_g. A wrong sign
        # is an odd number of directions of negative curvature: as IPOPT does, the free
        # variables' Hessian is then shifted by delta I.
        for tries, delta in enumerate(_DELTAS, start=1):
            ab, flat = self._ab, self._flat
            ab.fill(0.0)
            flat[self._pos] = vals
            flat[self._diag_pos] += lo + hi + delta * (1.0 - lo - hi)
            lu, piv, step, info = dgbsv(self.lower, self.upper, ab, rhs, overwrite_ab=1, overwrite_b=0)
            flips = np.count_nonzero(lu[self.lower + self.upper] < 0) + np.count_nonzero(piv != self._piv_id)
            minimum = info == 0 and flips % 2 == self.n_g % 2
            if minimum:
                break
        return step, info, minimum, tries

    def solve(self, x0: np.ndarray, lam_g0: np.ndarray, p: np.ndarray, lbx: np.ndarray,
              ubx: np.ndarray) -> NewtonResult:
        """Newton from (x0, lam_g0) for parameters p within [lbx, ubx], all scaled as the NLP."""
        t0 = time.perf_counter()
        self.lbx[:], self.ubx[:], self.nlp_par[:] = lbx, ubx, p
        n_c = self.n_x - self.n_g
        self._clip_lo = np.r_[lbx[:n_c], np.full(self.n_g, -np.inf)]
        self._clip_hi = np.r_[ubx[:n_c], np.full(self.n_g, np.inf)]
        self.z[:] = np.clip(x0, lbx, ubx)
        self.lam[:] = lam_g0
        self.held_lo[:] = -1.0  # no guess yet: every entry counts as changed
        status, ok, it, f, minimum = "max_iter", False, 0, np.nan, False
        r = np.zeros(self.n_x)
        # Backtracking on the l1 merit f + nu |g|_1 (nu above the multipliers): a step that
        # does not lower it is halved, up to _HALVINGS times; near a solution the full step
        # passes and the method is Newton's.
        last = None  # (z, lambda, dz, new lambda, f, |g|_1) of the step being tried
        alpha, nu = 1.0, 2.0 * max(1.0, float(np.max(np.abs(lam_g0), initial=0.0)))
        factorizations = halvings = 0
        with np.errstate(all="ignore"):
            for it in range(self.max_iter + 1):
                try:
                    resid, lo, hi, vals, rhs_x, rhs_g, r = self._step()
                except RuntimeError:  # CasADi's evaluation failed (NaN): treated as not finite
                    resid = np.full(5, np.nan)
                f, primal, dual, changed, g1 = resid
                finite = bool(np.all(np.isfinite(resid)))
                if last is not None and alpha > 0.5 ** _HALVINGS and (
                        not finite or f + nu * g1 > last[4] + nu * last[5] + 1e-9 * abs(last[4])):
                    alpha *= 0.5
                    halvings += 1
                    np.clip(last[0] + alpha * last[2], self._clip_lo, self._clip_hi, out=self.z)
                    self.lam[:] = last[1] + alpha * (last[3] - last[1])
                    continue
                if not finite:
                    status = "not finite"
                    break
                if changed == 0 and primal <= PRIMAL_TOL and dual <= DUAL_TOL:
                    inside = bool(np.all(self.z >= lbx - 1e-12) and np.all(self.z <= ubx + 1e-12))
                    ok = minimum and inside
                    status = ("Solve_Succeeded" if ok else "not a minimum (negative curvature)" if inside
                              else "a state left its bounds")
                    break
                if it == self.max_iter:
                    break
                self.held_lo[:], self.held_hi[:] = lo, hi
                rhs = self._rhs
                rhs[self._rank_x] = rhs_x
                rhs[self._rank_g] = rhs_g
                step, info, minimum, tries = self._factor_and_solve(vals, lo, hi, rhs)
                factorizations += tries
                if info != 0:
                    status = "singular KKT matrix"
                    break
                lam_new = step[self._rank_g]
                nu = max(nu, 2.0 * float(np.max(np.abs(lam_new), initial=0.0)))
                last = (self.z.copy(), self.lam.copy(), step[self._rank_x], lam_new, f, g1)
                alpha = 1.0
                self.z += last[2]
                # A free control that steps past a bound is put on it: the next guess then
                # holds it if the multiplier pushes it there (projected Newton).
                np.clip(self.z, self._clip_lo, self._clip_hi, out=self.z)
                self.lam[:] = lam_new
        x = np.clip(self.z, lbx, ubx)
        lam_x = np.where(lo + hi > 0, -r, 0.0) if ok else np.zeros(self.n_x)
        return NewtonResult(x, self.lam.copy(), lam_x, float(f), ok, it, status, time.perf_counter() - t0,
                            factorizations, halvings)

"""The parametrised SDP of Thm 1/2/3 (:class:`StructureSDP`), certify's backends."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike

from gym_nntrack.certify.backends.factored_lmi import _standard_structure, lmi_problem_from_structure
from gym_nntrack.certify.lmi import add_scaled
from gym_nntrack.sdp._threads import blas_limited
from gym_nntrack.sdp.barrier import solve_lowrank
from gym_nntrack.sdp.conic import _run_clarabel, svec_upper_colmajor
from gym_nntrack.sdp.problem import FloatArray, IntArray, _sym_index, unpack_symmetric

# -------------------------------------- the parametrised SDP of Thm 1/2/3 (certify's backends)
#: backends of :class:`StructureSDP`
STRUCTURE_BACKENDS: tuple[str, ...] = ("clarabel", "lowrank")


@dataclass
class _ConicForm:
    """Clarabel's ``b - A x in K`` for one structure, with a fixed sparsity pattern.

    ``A.data = data0 + apb[lam_of] * data_apb + ab[lam_of] * data_ab`` (entries of multiplier
    columns; ``lam_of`` indexes the multiplier of each such entry in ``lam_pos``), the
    objective-cap row (re-centring form) at ``cap_pos`` holds the objective weights of the
    variables ``cap_var``. ``b`` is ``b0`` with the margins and ``d^2`` written at the
    recorded rows.
    """

    indptr: IntArray
    indices: IntArray
    data0: FloatArray
    lam_pos: IntArray
    lam_of: IntArray
    data_apb: FloatArray
    data_ab: FloatArray
    cap_pos: IntArray
    cap_var: IntArray
    b0: FloatArray
    rows_main_diag: IntArray
    rows_p_diag: IntArray
    rows_q_diag: IntArray
    rows_d2: IntArray
    row_cap: int
    cones: list[Any]
    shape: tuple[int, int]


#: key under which :meth:`StructureSDP._solve_lowrank` hands the dual ray to :meth:`StructureSDP.solve`
#: (popped there into ``LMISolution.dual_ray``: arrays never reach the certificate's ``solver``)
_DUAL_RAY = "_dual_ray"


class StructureSDP:
    """The SDP of Thm 1/2/3 for one :class:`gym_nntrack.certify.lmi.LMIStructure`, without cvxpy.

    The same problem as :class:`gym_nntrack.certify.backends.cvxpy.CvxpyProblem` (docs/design.md
    section 3; variables ``P``, ``Lambda`` (, ``Q``), main LMI ``<= -eps I``, ``P >= eps I``
    (Thm 1: ``>= I``), ``Q >= q_min I``, region blocks
    ``[[d_j^2 / c, h_j], [h_j', blkdiag(P, Q)]] >= 0`` in the scaled variables
    ``c (P, Q, Lambda)``, ``c = min(d)^2``), with the same :meth:`solve` signature and
    :class:`gym_nntrack.certify.lmi.LMISolution` result, and two backends:

    * ``"clarabel"``: the conic form ``b - A x in K`` is assembled **once** (at construction)
      with a fixed sparsity pattern; a solve writes only the numbers that change -- the
      multiplier columns (linear in ``alpha beta`` and ``alpha + beta``), the margins and
      ``d^2`` in ``b``, the objective -- and calls Clarabel (:func:`_run_clarabel`). The
      re-centring problem (maximise an extra margin ``t`` with the objective capped, as
      :meth:`gym_nntrack.certify.backends.cvxpy.CvxpyProblem._recentred`) is a second form,
      built on first use.
    * ``"lowrank"``: :func:`solve_lowrank` on :func:`lmi_problem_from_structure` (factored
      data; its basis depends on the sectors, so the block list is rebuilt per solve). Its
      status is ``"optimal"`` only when it converged to its tolerances; it takes no
      re-centring step (the certificate's independent verification decides, as always).

    The ``"logdet"`` objective (majorisation-minimisation, :meth:`_solve_logdet`) runs on the
    ``"lowrank"`` backend only; :func:`gym_nntrack.certify.certify` routes it to the cvxpy problem
    for the other solvers.

    Parameters
    ----------
    structure : gym_nntrack.certify.lmi.LMIStructure
    backend : {"clarabel", "lowrank"}
    """

    def __init__(self, structure: Any, backend: str = "clarabel") -> None:
        if backend not in STRUCTURE_BACKENDS:
            raise ValueError(f"unknown backend {backend!r}; use one of {', '.join(STRUCTURE_BACKENDS)}")
        t0 = time.perf_counter()
        s = _standard_structure(structure)
        nxt, n = int(s.n_xt), int(s.n)
        self.structure = s
        self.backend = backend
        self.n_r = int(s.n_r) if s.theorem == "reference-set" else 0
        self.nP = nxt * (nxt + 1) // 2
        self.nQ = self.n_r * (self.n_r + 1) // 2
        self.n_vars = self.nP + n + self.nQ
        self._forms: dict[bool, _ConicForm] = {}
        self.n_assemblies = 0
        if backend == "clarabel":
            self._form(False)
        self.build_time_s = time.perf_counter() - t0
        self.n_solves = 0

    @property
    def recentres(self) -> bool:
        """Whether ``solve(..., recenter=...)`` takes a re-centring step (Clarabel backend only)."""
        return self.backend == "clarabel"

    # ------------------------------------------------------------------ assembly
    def _form(self, recentre: bool) -> _ConicForm:
        form = self._forms.get(recentre)
        if form is None:
            form = self._forms[recentre] = self._assemble(recentre)
            self.n_assemblies += 1
        return form

    def _assemble(self, recentre: bool) -> _ConicForm:
        import clarabel

        s = self.structure
        nxt, n, nr, nP = int(s.n_xt), int(s.n), self.n_r, self.nP
        N = nxt + n
        nv = self.n_vars + (1 if recentre else 0)
        aP, bP = _sym_index(nxt)
        aQ, bQ = _sym_index(nr)
        jL = nP + np.arange(n)
        blocks_A0: list[FloatArray] = []
        blocks_apb: list[FloatArray] = []
        blocks_ab: list[FloatArray] = []
        b_parts: list[FloatArray] = []
        cones: list[Any] = []
        row = 0
        rec: dict[str, list[int]] = {"main": [], "p": [], "q": [], "d2": []}

        def sym_coeffs(m: int, offset: int, a: IntArray, b: IntArray) -> FloatArray:
            # svec rows of -E_ab embedded at ``offset`` (s = svec(X) needs A = -svec)
            r, c, sc = svec_upper_colmajor(m)
            out = np.zeros((r.size, a.size))
            pos = {(int(i), int(j)): k for k, (i, j) in enumerate(zip(r, c, strict=True))}
            for k, (i, j) in enumerate(zip(a + offset, b + offset, strict=True)):
                t = pos[(int(min(i, j)), int(max(i, j)))]
                out[t, k] = -sc[t]
            return out

        # main LMI: s = svec(-F(P, Lam) - (eps [+ t]) I), so A = svec(coefficients of F)
        r, c, sc = svec_upper_colmajor(N)
        T = r.size
        A0, Aapb, Aab = _main_svec(s.main, r, c, sc, nv, {"P": 0, "lambda": nP})
        diag = np.flatnonzero(r == c)
        if recentre:
            A0[diag, nv - 1] = 1.0
        blocks_A0.append(A0)
        blocks_apb.append(Aapb)
        blocks_ab.append(Aab)
        b_parts.append(np.zeros(T))
        rec["main"] = list(row + diag)
        cones.append(clarabel.PSDTriangleConeT(N))
        row += T
        # P - p_min I >= 0 and Q - q_min I >= 0
        for m, off, a, b, key in ((nxt, 0, aP, bP, "p"), (nr, nP + n, aQ, bQ, "q")):
            if m == 0:
                continue
            rr, cc, _ = svec_upper_colmajor(m)
            blk = np.zeros((rr.size, nv))
            blk[:, off : off + a.size] = sym_coeffs(m, 0, a, b)
            blocks_A0.append(blk)
            b_parts.append(np.zeros(rr.size))
            rec[key] = list(row + np.flatnonzero(rr == cc))
            cones.append(clarabel.PSDTriangleConeT(m))
            row += rr.size
        # region blocks [[d_j^2, h_j], [h_j', Z]] >= 0, Z = blkdiag(P[, Q]) (s.region)
        if s.region is not None:
            m = s.region.size
            rr, cc, sc_r = svec_upper_colmajor(m)
            blk = np.zeros((rr.size, nv))
            var_cols = {"P": (0, aP, bP), "Q": (nP + n, aQ, bQ)}
            offsets = s.region.offsets()
            for name, _ in s.region.variables:
                col, a_, b_ = var_cols[name]
                blk[:, col : col + a_.size] = sym_coeffs(m, offsets[name], a_, b_)
            hrow = np.flatnonzero((rr == 0) & (cc > 0))
            for h in s.region.H:
                bj = np.zeros(rr.size)
                bj[hrow] = sc_r[hrow] * h[cc[hrow] - 1]
                blocks_A0.append(blk)
                b_parts.append(bj)
                rec["d2"].append(row)  # svec position 0 is (0, 0)
                cones.append(clarabel.PSDTriangleConeT(m))
                row += rr.size
        # Lambda >= 0 [, t >= 0, 1e6 - t >= 0, cap - w'x >= 0]
        k = n + (3 if recentre else 0)
        blk = np.zeros((k, nv))
        blk[np.arange(n), jL] = -1.0
        bk = np.zeros(k)
        if recentre:
            blk[n, nv - 1] = -1.0
            blk[n + 1, nv - 1] = 1.0
            bk[n + 1] = 1e6
        row_cap = row + n + 2 if recentre else -1
        blocks_A0.append(blk)
        b_parts.append(bk)
        cones.append(clarabel.NonnegativeConeT(k))
        A0 = np.vstack(blocks_A0)
        pad = A0.shape[0] - T
        Aapb = np.vstack([blocks_apb[0], np.zeros((pad, nv))])
        Aab = np.vstack([blocks_ab[0], np.zeros((pad, nv))])
        b0 = np.concatenate(b_parts)
        # the sign cone first, as cvxpy orders Clarabel's cones: the same order gives the same
        # iterates (and statuses) as cvxpy+Clarabel on the borderline instances of the tests
        nrow = A0.shape[0]
        perm = np.concatenate([np.arange(nrow - k, nrow), np.arange(nrow - k)])
        inv = np.empty(nrow, np.int64)
        inv[perm] = np.arange(nrow)
        A0, Aapb, Aab, b0 = A0[perm], Aapb[perm], Aab[perm], b0[perm]
        cones = cones[-1:] + cones[:-1]
        rec = {key: [int(inv[i]) for i in val] for key, val in rec.items()}
        row_cap = int(inv[row_cap]) if recentre else -1
        mask = (A0 != 0) | (Aapb != 0) | (Aab != 0)
        cap_var = np.concatenate([np.flatnonzero(aP == bP), nP + n + np.flatnonzero(aQ == bQ)]).astype(
            np.int64
        )
        if recentre:
            mask[row_cap, cap_var] = True
        cols, rows = np.nonzero(mask.T)  # column-major order (CSC)
        indptr = np.concatenate([[0], np.cumsum(np.bincount(cols, minlength=nv))]).astype(np.int64)
        lam_pos = np.flatnonzero((cols >= nP) & (cols < nP + n))
        cap_pos = np.flatnonzero(rows == row_cap) if recentre else np.zeros(0, np.int64)
        return _ConicForm(
            indptr=indptr,
            indices=rows.astype(np.int64),
            data0=A0[rows, cols],
            lam_pos=lam_pos,
            lam_of=(cols[lam_pos] - nP).astype(np.int64),
            data_apb=Aapb[rows[lam_pos], cols[lam_pos]],
            data_ab=Aab[rows[lam_pos], cols[lam_pos]],
            cap_pos=cap_pos,
            cap_var=cols[cap_pos].astype(np.int64),
            b0=b0,
            rows_main_diag=np.asarray(rec["main"], np.int64),
            rows_p_diag=np.asarray(rec["p"], np.int64),
            rows_q_diag=np.asarray(rec["q"], np.int64),
            rows_d2=np.asarray(rec["d2"], np.int64),
            row_cap=row_cap,
            cones=cones,
            shape=(A0.shape[0], nv),
        )

    # ------------------------------------------------------------------ solve
    @blas_limited
    def solve(
        self,
        sectors: Any,
        d: ArrayLike | None = None,
        *,
        objective: str = "trace",
        eps: float = 1e-6,
        q_weight: float = 1.0,
        p_weight: float = 1e-4,
        q_min: float | None = None,
        scale: bool = True,
        recenter: float | None = None,
        logdet_steps: int = 8,
        **options: Any,
    ) -> Any:
        """Set the numbers and solve; never raises on solver failure (the status says it).

        Arguments as :meth:`gym_nntrack.certify.backends.cvxpy.CvxpyProblem.solve` (objectives ``"trace"`` and
        ``"range"``, and ``"logdet"`` on the ``"lowrank"`` backend: :meth:`_solve_logdet`);
        ``options`` are Clarabel settings or :func:`solve_lowrank` keywords.
        """

        s = self.structure
        if objective not in ("trace", "range", "logdet"):
            raise ValueError(f"objective {objective!r} is not supported here (use 'trace' or 'range')")
        if objective == "logdet" and self.backend != "lowrank":
            raise ValueError("objective 'logdet' needs the 'lowrank' backend here")
        if objective == "range" and s.theorem != "reference-set":
            raise ValueError("objective 'range' is for the reference-set theorem (Thm 3)")
        a = np.asarray(sectors.alpha, dtype=np.float64)
        b = np.asarray(sectors.beta, dtype=np.float64)
        if a.shape != (s.n,) or b.shape != (s.n,):
            raise ValueError(f"sectors must have {s.n} entries")
        c = 1.0
        d2 = None
        if s.H is not None:
            if d is None:
                raise ValueError("local theorems need d")
            dd = np.broadcast_to(np.asarray(d, dtype=np.float64), (s.n1,))
            c = float(np.min(dd) ** 2) if scale else 1.0
            d2 = dd**2 / c
        p_min = 1.0 if s.theorem == "global" else float(eps)
        q_lo = float(eps if q_min is None else max(q_min * c, eps))
        w_p, w_q = (p_weight, 1.0) if objective == "range" else (1.0, q_weight)
        t0 = time.perf_counter()
        if objective == "logdet" and s.theorem != "global":
            return self._solve_logdet((a, b, d2, eps, p_min, q_lo), c, t0, options, logdet_steps)
        if self.backend == "lowrank":
            status, x, info = self._solve_lowrank(a, b, d2, eps, p_min, q_lo, w_p, w_q, options)
        else:
            q = self._weights(w_p, w_q, self.n_vars)
            status, x, info = self._solve_clarabel(False, a, b, d2, eps, p_min, q_lo, q, 0.0, options)
        ray = info.pop(_DUAL_RAY, None)
        info.update(name=self.backend, scale=c)
        sol = self._solution(status, x, c, info, t0, w_p, w_q)
        sol.dual_ray = ray
        if recenter is None or self.backend != "clarabel" or sol.P is None:
            return sol
        # re-centring: objective within (1 + recenter) of the optimum, maximise the margin t
        q = np.zeros(self.n_vars + 1)
        q[-1] = -1.0
        cap = sol.value * (1.0 + recenter) + 1e-12
        t1 = time.perf_counter()
        status2, x2, info2 = self._solve_clarabel(
            True, a, b, d2, eps, p_min, q_lo, q, cap, options, self._weights(w_p, w_q, self.n_vars)
        )
        merged = dict(sol.solver)
        for key in ("solve_time_s", "iterations"):
            merged[key] = merged.get(key, 0) + info2[key]
        merged.update(status=status2, recentred=True, primary_status=sol.status, recenter=recenter)
        merged["wall_time_s"] = sol.solver["wall_time_s"]
        out = self._solution(status2, None if x2 is None else x2[:-1], c, merged, t1, w_p, w_q)
        out.solver["wall_time_s"] += sol.solver["wall_time_s"]
        return out if out.P is not None else sol

    def _weights(self, w_p: float, w_q: float, size: int) -> FloatArray:
        q = np.zeros(size)
        aP, bP = _sym_index(int(self.structure.n_xt))
        q[np.flatnonzero(aP == bP)] = w_p
        if self.nQ:
            aQ, bQ = _sym_index(self.n_r)
            q[self.nP + int(self.structure.n) + np.flatnonzero(aQ == bQ)] = w_q
        return q

    def _solve_clarabel(
        self,
        recentre: bool,
        a: FloatArray,
        b: FloatArray,
        d2: FloatArray | None,
        eps: float,
        p_min: float,
        q_lo: float,
        q: FloatArray,
        cap: float,
        options: dict[str, Any],
        cap_weights: FloatArray | None = None,
    ) -> tuple[str, FloatArray | None, dict[str, Any]]:
        f = self._form(recentre)
        data = f.data0.copy()
        ab, apb = (a * b)[f.lam_of], (a + b)[f.lam_of]
        data[f.lam_pos] += apb * f.data_apb + ab * f.data_ab
        if recentre:
            assert cap_weights is not None
            data[f.cap_pos] = cap_weights[f.cap_var]
        bb = f.b0.copy()
        bb[f.rows_main_diag] = -eps
        bb[f.rows_p_diag] = -p_min
        bb[f.rows_q_diag] = -q_lo
        if d2 is not None:
            bb[f.rows_d2] = d2
        if recentre:
            bb[f.row_cap] = cap
        A = sp.csc_matrix((data, f.indices, f.indptr), shape=f.shape)
        status, x, iters, solve_time, raw = _run_clarabel(q, A, bb, f.cones, options)
        self.n_solves += 1
        ok = x.size == f.shape[1] and np.all(np.isfinite(x))
        info = {"status": status, "solve_time_s": solve_time, "iterations": iters, "clarabel_status": raw}
        return status, x if ok else None, info

    def _solve_lowrank(
        self,
        a: FloatArray,
        b: FloatArray,
        d2: FloatArray | None,
        eps: float,
        p_min: float,
        q_lo: float,
        w_p: float,
        w_q: float,
        options: dict[str, Any],
        weights: FloatArray | None = None,
    ) -> tuple[str, FloatArray | None, dict[str, Any]]:
        s = self.structure
        pb = lmi_problem_from_structure(
            s,
            a,
            b,
            None if d2 is None else np.sqrt(d2),
            eps=eps,
            p_min=p_min,
            p_weight=w_p,
            q_weight=w_q,
            q_min=q_lo if self.nQ else None,
        )
        if weights is not None:
            pb = dataclasses.replace(pb, c=weights)
        options = dict(options)
        if options.pop("adaptive_margin", True) and options.get("method", "primal-dual") == "primal-dual":
            options.setdefault("margin_rule", self._margin_rule(a, b))
        if options.get("method", "primal-dual") == "primal-dual" and not pb.logdet_blocks:
            options.setdefault("keep_dual", True)  # the dual ray of an "infeasible" (dual_ray)
        res = solve_lowrank(pb, **options)
        self.n_solves += 1
        penalty = options.get("multiplier_penalty", 1e-8)
        if res.status in ("numerical_error", "max_iterations") and penalty < 1e-6 and "method" not in options:
            # the dual residual stalled (huge multipliers): once more with a 100x larger penalty
            # on the multipliers (primal-dual method, solve_primal_dual's multiplier_penalty)
            first = res
            res = solve_lowrank(pb, **dict(options, multiplier_penalty=1e-6))
            res.solve_time += first.solve_time
            res.iterations += first.iterations
            res.info["first_status"] = first.status
            self.n_solves += 1
        info = {"status": res.status, "solve_time_s": res.solve_time, "iterations": res.iterations}
        info.update({k: v for k, v in res.info.items() if isinstance(v, (int, float, bool, str))})
        if res.status == "infeasible" and "dual" in res.info:
            info[_DUAL_RAY] = (res.info["dual"], res.info["dual_sign"])
        return res.status, res.y, info

    def _matrix_weights(self, WP: FloatArray, WQ: FloatArray | None) -> FloatArray:
        """The objective vector of ``tr(W_P P) + tr(W_Q Q)`` over ``[svec P, lambda, svec Q]``."""
        q = np.zeros(self.n_vars)
        aP, bP = _sym_index(int(self.structure.n_xt))
        q[: self.nP] = WP[aP, bP] * np.where(aP == bP, 1.0, 2.0)
        if self.nQ and WQ is not None:
            aQ, bQ = _sym_index(self.n_r)
            q[self.nP + int(self.structure.n) :] = WQ[aQ, bQ] * np.where(aQ == bQ, 1.0, 2.0)
        return q

    def _solve_logdet(
        self, data: tuple[Any, ...], c: float, t0: float, options: dict[str, Any], steps: int
    ) -> Any:
        """``min log det P [+ log det Q]`` (the largest ellipsoid) by majorisation-minimisation,
        as :meth:`gym_nntrack.certify.backends.cvxpy.CvxpyProblem.solve`: ``log det`` is concave,
        so its tangent at the current ``P_k`` (``tr(P_k^-1 P)`` up to a constant) majorises it, and
        each step solves the weighted-trace SDP ``min tr(P_k^-1 P) [+ tr(Q_k^-1 Q)]`` on the fast
        path, from ``W = I``; up to ``steps`` steps, stopping when ``log det`` improves by less
        than 1e-4. The best point is returned, with ``mm_steps`` and the summed iterations and times."""
        nxt = int(self.structure.n_xt)
        WP: FloatArray = np.eye(nxt)
        WQ: FloatArray | None = np.eye(self.n_r) if self.nQ else None
        best: tuple[str, FloatArray, dict[str, Any], FloatArray] | None = None
        best_ld = np.inf
        total = {"solve_time_s": 0.0, "iterations": 0}
        first: tuple[str, FloatArray | None, dict[str, Any]] | None = None
        k = 0
        for k in range(1, steps + 1):
            q = self._matrix_weights(WP, WQ)
            status, x, info = self._solve_lowrank(*data, 1.0, 1.0, options, weights=q)
            info.pop(_DUAL_RAY, None)  # an "infeasible" step ends the search (no Farkas search here)
            total["solve_time_s"] += info["solve_time_s"]
            total["iterations"] += info["iterations"]
            first = first or (status, x, info)
            if status != "optimal" or x is None:
                break
            P = unpack_symmetric(x, slice(0, self.nP), nxt)
            Q = unpack_symmetric(x, slice(self.nP + int(self.structure.n), self.n_vars), self.n_r)
            ld = _logdet_pd(P) + (_logdet_pd(Q) if self.nQ else 0.0)
            improved = best_ld - ld
            if ld < best_ld:
                best, best_ld = (status, x, info, q), ld
            if k > 1 and improved < 1e-4:
                break
            WP = _sym_inv(P)
            WQ = _sym_inv(Q) if self.nQ else None
        if best is None:
            assert first is not None
            status, x, info = first
            info.update(total, name=self.backend, scale=c, mm_steps=k)
            return self._solution(status, x, c, info, t0, 1.0, 1.0)
        status, x, info, q = best
        info = dict(info, **total, name=self.backend, scale=c, mm_steps=k, status=status)
        sol = self._solution(status, x, c, info, t0, 1.0, 1.0)
        sol.value = float(q @ x[: self.n_vars])
        return sol

    def _margin_rule(self, a: FloatArray, b: FloatArray) -> Callable[[FloatArray], float]:
        """``y -> `` the floating-point error bound of the check of the main LMI at ``y``.

        :meth:`gym_nntrack.certify.certificate.Certificate.verify` accepts the main LMI when its largest
        eigenvalue plus :func:`gym_nntrack.certify.lmi.main_lmi_error_bound` is below zero. Both are
        homogeneous of degree one in ``(P, Lambda)``, so the bound at the solver's (scaled)
        variables is the margin the scaled main LMI needs; :func:`solve_primal_dual` raises the
        margin above it before converging. The check itself is unchanged.
        """
        from gym_nntrack.certify.lmi import main_lmi_error_bound

        s = self.structure
        nxt, n, nP = int(s.n_xt), int(s.n), self.nP

        def rule(y: FloatArray) -> float:
            P = unpack_symmetric(y, slice(0, nP), nxt)
            return main_lmi_error_bound(s, P, np.maximum(y[nP : nP + n], 0.0), a, b)

        return rule

    def _solution(
        self,
        status: str,
        x: FloatArray | None,
        c: float,
        info: dict[str, Any],
        t0: float,
        w_p: float,
        w_q: float,
    ) -> Any:
        from gym_nntrack.certify.lmi import LMISolution

        info["wall_time_s"] = time.perf_counter() - t0
        ok = status in ("optimal", "optimal_inaccurate") and x is not None
        if not ok:
            return LMISolution(status, None, None, None, float("nan"), info)
        assert x is not None
        nxt, n = int(self.structure.n_xt), int(self.structure.n)
        P = unpack_symmetric(x, slice(0, self.nP), nxt) / c
        lam = x[self.nP : self.nP + n] / c
        Q = unpack_symmetric(x, slice(self.nP + n, self.n_vars), self.n_r) / c if self.nQ else None
        value = float(self._weights(w_p, w_q, self.n_vars) @ x[: self.n_vars])
        return LMISolution(status, P, Q, lam, value, info)


def _main_svec(
    lmi: Any, r: IntArray, c: IntArray, sc: FloatArray, nv: int, col: dict[str, int]
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """svec (upper triangle ``(r, c)``, scaling ``sc``) of the coefficients of the main LMI,
    from its congruences (:attr:`gym_nntrack.certify.lmi.MainLMI.expanded`).

    Returns ``(A0, A_apb, A_ab)`` (``T x nv``): the coefficient of a multiplier column is
    ``A0 + (alpha + beta) A_apb + alpha beta A_ab`` (its monomial picks the array), the ``P``
    columns (svec of ``P`` from ``col["P"]``) are in ``A0``. The coefficient of ``P_ab`` in
    ``M' P N`` is ``m_a n_b' + m_b n_a'`` (halved on the diagonal), in ``M' P N + N' P M`` that
    plus its transpose; that of ``lambda_j`` in ``M' diag(lambda) N`` is ``m_j n_j'``.
    """
    T = r.size
    out = {"1": np.zeros((T, nv)), "alpha+beta": np.zeros((T, nv)), "alpha*beta": np.zeros((T, nv))}
    acc_P: FloatArray | None = None
    aP = bP = np.zeros(0, np.int64)
    written: set[str] = set()
    cols = {k: (M[:, r], M[:, c]) for k, M in lmi.matrices.items()}  # entries at (r, c), once
    for t in lmi.expanded:
        M = lmi.matrices[t.left]
        (MR, MC), (NR, NC) = cols[t.left], cols[t.right]
        if t.variable == "lambda":
            x = MR.T * NC.T if t.left == t.right else MR.T * NC.T + NR.T * MC.T
            jL = col["lambda"] + np.arange(M.shape[0])
            y = sc[:, None] * (t.coef * x)
            out[t.monomial][:, jL] = y if t.monomial not in written else out[t.monomial][:, jL] + y
            written.add(t.monomial)
            continue
        aP, bP = _sym_index(M.shape[0])
        prods = [MR[aP].T * NC[bP].T, MR[bP].T * NC[aP].T]
        if t.left != t.right:
            prods += [NR[aP].T * MC[bP].T, NR[bP].T * MC[aP].T]
        for x in prods:
            acc_P = add_scaled(acc_P, t.coef, x)
    if acc_P is not None:
        half = np.where(aP == bP, 0.5, 1.0)
        out["1"][:, col["P"] : col["P"] + aP.size] = sc[:, None] * half[None, :] * acc_P
    return out["1"], out["alpha+beta"], out["alpha*beta"]


def _sym_inv(M: FloatArray) -> FloatArray:
    inv = np.linalg.inv(0.5 * (M + M.T))
    return 0.5 * (inv + inv.T)


def _logdet_pd(M: FloatArray) -> float:
    sign, val = np.linalg.slogdet(M)
    return float(val) if sign > 0 else np.inf

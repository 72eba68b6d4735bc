"""A small LMI description and fast solvers for it, independent of cvxpy (package ``gym_nntrack.sdp``).

Problem form (one sign convention throughout: every block is **positive semidefinite**)::

    minimize    c'y  [ - log det F_L(y) ]
    subject to  F_k(y) = F_k0 + sum_i y_i F_ki  >= 0      (k = 1..K)
                y_i >= 0                                   (i in ``nonneg``)

A strict LMI such as the main LMI of Thm 1/2/3 (``M(P, Lam) < 0``) is posed with a margin,
``-M(P, Lam) - eps I >= 0``; ``P > 0`` becomes ``P - eps I >= 0`` (docs/design.md section 3,
"Strictness").

Every block stores its coefficients in a factored, shared-basis form: a basis ``U_k``
(``m_k x r_k``) and, for each variable, a small sparse symmetric matrix ``D_ki`` with
``F_ki = U_k D_ki U_k'``. For the layered LMI of the paper this is the natural form: each
multiplier term ``lambda_j R_phi' [[-2ab, a+b], [a+b, -2]]_j R_phi`` has rank 2 and each
entry of ``P`` enters through ``[At, Bt N_l]' E_ab [At, Bt N_l] - [I, 0]' E_ab [I, 0]`` (rank
<= 4), so ``D_ki`` has at most 3 non-zeros in the basis ``U = [I | [At, Bt N_l]' | [N0, N]']``.
Small blocks use ``U = I`` (dense coefficients).

Backends
--------
:func:`solve_clarabel`
    Assembles the conic form ``A y + s = b`` with scipy.sparse and calls the Clarabel
    Python API directly (no cvxpy compilation). Clarabel's ``PSDTriangleConeT(m)`` takes
    the upper triangle in column-major order with off-diagonal entries scaled by
    ``sqrt(2)``. Fast for small blocks; Clarabel forms a dense ``(m(m+1)/2)^2`` scaling
    block per PSD cone, which is what makes large LMIs slow (docs/design.md section 6).
:func:`solve_primal_dual` (the default of :func:`solve_lowrank`)
    An infeasible-start primal-dual interior-point method (Nesterov-Todd direction,
    Mehrotra predictor-corrector) whose Schur complement is formed from the same factored
    data as the barrier method's Hessian; tens of iterations on the paper's LMIs. A basis with
    sparse columns (the main LMI's: each neuron's column is its own unit vector plus a row of
    ``[N0, N]``, supported on the previous layer) is grouped by support
    (``factored.SparseBasis``), so ``W U`` and ``U' W U`` cost a fraction of the dense products.
:func:`solve_lowrank` with ``method="barrier"``
    A primal barrier (interior-point) method that exploits the factored data: Newton
    steps on ``t c'y - sum_k log det F_k(y) - sum log y_i`` with the Hessian
    ``H_ij = tr(S^-1 F_i S^-1 F_j)`` formed from ``W = U' S^-1 U`` (one Cholesky of each
    block per evaluation), a phase 1 (maximise ``s`` with ``F_k(y) - s I >= 0``), and
    honest statuses.

Both return an :class:`SDPResult`. **A solver status is not a certificate**: every caller
verifies the returned ``y`` independently (:meth:`LMIProblem.min_eigenvalues`, i.e. the
eigenvalues of the assembled blocks), which is what makes a fast or alternative solver safe
to use.

Modules
-------
``problem`` (the factored data: :class:`LMIBlock`, :class:`LMIProblem`, :class:`SDPResult`),
``conic`` (Clarabel), ``factored`` (evaluation helpers shared by the interior-point methods),
``primal_dual`` and ``barrier`` (the interior-point methods), ``farkas`` (candidate dual
certificates of infeasibility: the primal-dual method's ray (the claiming solve's own when the
caller passes it, else a feasibility solve's), projected, then, each only if the previous
point fails the caller's check, the largest-margin dual point of the homogeneous problem (one
primal-dual solve, ``farkas.margin_dual``) and the ray polished to the largest-margin dual
point near it by one Clarabel solve, ``farkas.polish_dual``),
``_threads`` (BLAS limits): none imports the certification modules. The paper-specific
part, the LMIs of Thm 1/2/3 in this factored form and :class:`StructureSDP`, is certify's
(``gym_nntrack.certify.backends.factored_lmi`` and ``.structure``).
"""

from gym_nntrack.sdp._threads import BLAS_THREADS, blas_limited
from gym_nntrack.sdp.barrier import solve_lowrank
from gym_nntrack.sdp.conic import solve_clarabel, svec_upper_colmajor
from gym_nntrack.sdp.farkas import farkas_dual
from gym_nntrack.sdp.primal_dual import solve_primal_dual
from gym_nntrack.sdp.problem import LMIBlock, LMIProblem, SDPResult, unpack_symmetric

__all__ = [
    "LMIBlock",
    "LMIProblem",
    "SDPResult",
    "solve_clarabel",
    "solve_lowrank",
    "solve_primal_dual",
    "svec_upper_colmajor",
    "unpack_symmetric",
    "BLAS_THREADS",
    "blas_limited",
    "farkas_dual",
]

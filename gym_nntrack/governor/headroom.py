"""The size ``S`` of the level's rounding terms, for the governor's head-room (docs/design.md 4).

:class:`~gym_nntrack.governor.core.ReferenceGovernor` accepts a new reference only at a level
``<= 1 - h`` with ``h = max(16 eps, 16 eps S)``: the same level evaluated in another order or
batch shape (a user's ``certificate.level(xt, r_hat)``) can round differently by about
``S eps``, and an accepted point must read ``<= 1`` there too.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["rounding_size"]


def rounding_size(fn: Any, P: ArrayLike, Q: ArrayLike | None, r_nom: Any, ref: Any | None) -> float:
    """``S``: the largest value of ``|e|'|P||e| + 2 |P e|'(|xt| + |xt*|) + |d|'|Q||d| +
    2 |Q d|'(|r| + |r_nom|)`` (``e = xt - xt*(r)``, ``d = r - r_nom``) on the boundary of the
    certified set.

    Sampled at 257 references (Thm 3: over the ellipse ``Q``; Thm 2: its one reference ``ref``,
    no ``Q`` term) times the ``P`` axes and 16 fixed random directions: the size of the rounding
    of ``e`` and of the quadratic forms, which is what two evaluation orders of the same level
    can differ by (measured: up to about ``S`` eps; the head-room is 16 times that).

    Parameters
    ----------
    fn : LevelFunction
        The certificate's level function (its ``xt_star``).
    P, Q : arrays
        The certificate's matrices (``Q`` None for Thm 2).
    r_nom : (n_r,) array
        Thm 3: the nominal reference; Thm 2: the certificate's reference.
    ref : (n_r,) array or None
        Thm 2: the certificate's reference; None for Thm 3.
    """
    P = np.asarray(P, dtype=np.float64)
    n = P.shape[0]
    rng = np.random.default_rng(0)
    _, V = np.linalg.eigh(P)
    dirs = np.vstack([V.T, -V.T, rng.standard_normal((16, n))])
    dirs /= np.sqrt(np.einsum("ki,ij,kj->k", dirs, P, dirs))[:, None]  # unit P-norm
    r_nom = np.asarray(r_nom, dtype=np.float64)
    n_r = r_nom.size
    if ref is None:
        Qa = np.asarray(Q, dtype=np.float64)
        if n_r == 1:
            u = np.linspace(-1.0, 1.0, 257)[:, None]
        else:
            g = rng.standard_normal((257, n_r))
            u = g / np.linalg.norm(g, axis=1, keepdims=True) * rng.random((257, 1)) ** (1 / n_r)
        refs = r_nom + np.linalg.solve(np.linalg.cholesky(Qa).T, u.T).T
        rad = np.sqrt(np.maximum(1.0 - np.sum(u * u, axis=1), 0.0))
    else:
        refs = np.asarray(ref, dtype=np.float64)[None]
        rad, Qa = np.ones(1), np.zeros((n_r, n_r))
    stars = fn.xt_star(refs)
    e = (rad[:, None, None] * dirs[None]).reshape(-1, n)  # (refs x dirs, n)
    star = np.repeat(stars, dirs.shape[0], axis=0)
    r = np.repeat(refs, dirs.shape[0], axis=0)
    d = r - r_nom
    xt = star + e
    terms = (
        (np.abs(e) @ np.abs(P) * np.abs(e)).sum(-1)
        + 2 * (np.abs(e @ P) * (np.abs(xt) + np.abs(star))).sum(-1)
        + (np.abs(d) @ np.abs(Qa) * np.abs(d)).sum(-1)
        + 2 * (np.abs(d @ Qa) * (np.abs(r) + np.abs(r_nom))).sum(-1)
    )
    return float(np.max(terms))

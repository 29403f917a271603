"""Optimal fibre length and tendon slack length of a subject's muscles.

The method of Modenese, Ceseracciu, Reggiani & Lloyd, *Estimation of musculotendon
parameters for scaled and subject specific musculoskeletal models using an optimization
technique*, J Biomech 49(2):141-148, 2016: sample the joints' range of motion; on the
template, compute each muscle's normalised fibre length ``n(q) = l_f(q) / l_opt`` from its
musculotendon length ``l_mt(q)`` (rigid tendon: ``l_f cos(alpha) = l_mt - l_ts``); on the
subject, find the ``l_opt'`` and ``l_ts'`` for which the same normalised fibre lengths
result over the same poses -- the linear least squares

    minimise  sum_q ( l_ts' + l_opt' n(q) c(q) - l_mt'(q) )^2

over ``(l_ts', l_opt')``, with ``c(q) = cos(alpha(q))`` the template's pennation factor
(1 for MuJoCo muscles, which have none). Lengths in any one unit (mm here).
"""

from __future__ import annotations

import numpy as np

from ..model import TemplateError

__all__ = ["fit_fibre_and_slack", "mujoco_normalised_length"]


def fit_fibre_and_slack(subject_lengths: np.ndarray, normalised: np.ndarray,
                        pennation_cos: np.ndarray | float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Subject's ``(l_opt (M,), l_ts (M,))`` so that ``l_ts + l_opt n c ~ l_mt`` in least
    squares over the sampled poses (Modenese et al. 2016).

    ``subject_lengths`` (S, M): the subject's musculotendon lengths at S poses; ``normalised``
    (S, M): the template's normalised fibre lengths at the same poses; ``pennation_cos``
    (S, M) or a scalar. A muscle whose template fibre length does not change over the poses
    (``n`` constant) has no fit: it raises, since its range of motion was not sampled.
    """
    L = np.asarray(subject_lengths, dtype=float)
    n = np.asarray(normalised, dtype=float) * np.asarray(pennation_cos, dtype=float)
    if L.shape != n.shape or L.ndim != 2 or len(L) < 2:
        raise TemplateError("fit_fibre_and_slack needs (poses, muscles) arrays of one shape, "
                            ">= 2 poses")
    nm, lm = n.mean(axis=0), L.mean(axis=0)
    dn, dl = n - nm, L - lm
    var = (dn * dn).sum(axis=0)
    flat = var <= 1e-12 * np.maximum(nm * nm, 1e-300) * len(n)
    if np.any(flat):
        raise TemplateError(f"{int(flat.sum())} muscles keep one fibre length over the sampled "
                            "poses: sample the joints they cross")
    l_opt = (dn * dl).sum(axis=0) / var
    return l_opt, lm - l_opt * nm


def mujoco_normalised_length(lengths: np.ndarray, lengthrange: np.ndarray,
                             operating: np.ndarray) -> np.ndarray:
    """MuJoCo's normalised fibre length of a muscle actuator (``mju_muscleGain``):
    ``L0 = (lr1 - lr0) / (r1 - r0)``, ``n = r0 + (l - lr0) / L0``, for actuator lengths
    ``lengths`` (S, M), ``lengthrange`` (M, 2) and the operating range ``gainprm[0:2]``
    (M, 2). Equivalently ``l = LT + L0 n`` with tendon length ``LT = lr0 - r0 L0``."""
    lr = np.asarray(lengthrange, dtype=float)
    r = np.asarray(operating, dtype=float)
    L0 = (lr[:, 1] - lr[:, 0]) / (r[:, 1] - r[:, 0])
    return r[:, 0] + (np.asarray(lengths, dtype=float) - lr[:, 0]) / L0

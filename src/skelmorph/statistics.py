"""Statistical shape model over all bones of a skeleton (Gilles, Reveret & Pai 2010, sec. 3.4).

Training shapes are instances of one template (same vertices, so correspondence is
free). Each bone's rigid transform is removed separately (generalised Procrustes per
bone), then one PCA runs on all bones' vertices together: the modes carry the bones'
mutual correlation and no pose.

Metric
------
Everything is mass-weighted with the template's lumped vertex masses ``m_i`` (mm²,
area), normalised to ``w_i = m_i / Σ m``. For displacement fields ``a, b`` (N, 3)::

    <a, b>_W = Σ_i w_i a_i · b_i        (mm²: the area-weighted mean of a_i · b_i)

The modes ``φ_k`` are orthonormal in this metric, so a unit mode moves the vertices by
1 mm (area-weighted RMS), and ``σ_k`` (mm) is the area-weighted RMS vertex
displacement of a one-standard-deviation excursion along mode ``k``. Weighting by area
makes the model independent of mesh resolution (a finely meshed bone does not count
more than a coarse one of the same size).

Per-bone alignment
------------------
The rotation of bone ``b`` of ``P`` onto the mean ``M`` is the polar rotation of
``H_b = Σ_{i∈b} w_i (M_i - M̄_b)(P_i - P̄_b)ᵀ`` (det +1; never a reflection). With
``scale=True`` the scale is the *tangent-space* one,
``s_b = Σ w |M_i - M̄_b|² / tr(R_bᵀ H_b)``, which places the aligned bone on the
tangent plane of the mean (Cootes' choice; Umeyama's would be ``tr(R_bᵀ H_b) / Σ w
|P_i - P̄_b|²``). Both give 1 at the mean; the tangent one makes the constraints on the
aligned shapes linear, so that the model's own span is reproduced exactly by
:func:`project`.

File format
-----------
:meth:`ShapeModel.save` writes a NumPy ``.npz`` archive (uncompressed, no pickles) with
a ``header`` entry: a JSON string ``{"format": "skelmorph.shape_model", "version": 1,
"units": "mm", "metric": "area-weighted", "scale_aligned", "n_training", "synthetic",
"bone_names", "n_vertices", "n_modes"}``, and the arrays ``mean (N,3)``, ``modes (K,3N)``
(row ``k`` is ``φ_k`` flattened as x0, y0, z0, x1, ...), ``sigma (K,)``,
``explained_variance_ratio (K,)``, ``vertex_bone (N,)``, ``faces (F,3)``, ``masses (N,)``.
"""

from __future__ import annotations

import io
import json
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from numba import njit

from .geometry.rotations import polar_rotation
from .model import Template, TemplateError

FORMAT_NAME = "skelmorph.shape_model"
FORMAT_VERSION = 1
_ARRAYS = ("mean", "modes", "sigma", "explained_variance_ratio", "vertex_bone", "faces", "masses")

__all__ = [
    "ShapeModel",
    "ShapeModelError",
    "align_to_mean",
    "build_shape_model",
    "pose_like_template",
    "principal_angles",
    "project",
    "reconstruction_error",
    "render_modes",
    "scaling_model",
    "scores",
    "synthesise",
    "without_bone_motion",
]


class ShapeModelError(TemplateError):
    """A shape model, its input or its file is invalid (one-line message with the fix)."""


# ---------------------------------------------------------------------------- model
@dataclass(eq=False)
class ShapeModel:
    """A linear model of skeleton shape in per-bone aligned coordinates (mm).

    Attributes
    ----------
    mean : (N, 3) float
        Procrustes mean shape (mm); each bone sits in the gauge of the build's
        reference (the template's rest bone when a template was given).
    modes : (K, 3N) float
        Modes ``φ_k``, orthonormal in the area-weighted metric ``<a,b>_W`` (see module
        docstring); row ``k`` reshapes to (N, 3).
    sigma : (K,) float
        Standard deviation of each mode's scores (mm, area-weighted RMS displacement).
    explained_variance_ratio : (K,) float
        ``σ_k² / total variance`` of the training set (sums to <= 1).
    vertex_bone : (N,) int
        Bone label of each vertex; ``bone_names`` names the labels.
    bone_names : list of str
    faces : (F, 3) int
        The template's triangles (for pictures).
    masses : (N,) float
        Lumped vertex masses (mm²) that define the metric.
    scale_aligned : bool
        Per-bone scale was removed too (then :func:`project` removes and restores it).
    n_training : int
        Number of training instances (0 for a synthetic model).
    synthetic : bool
        The modes were made up (e.g. :func:`scaling_model`), not learnt.

    The model is treated as immutable: :func:`project` caches precomputed arrays on it.
    """

    mean: np.ndarray
    modes: np.ndarray
    sigma: np.ndarray
    explained_variance_ratio: np.ndarray
    vertex_bone: np.ndarray
    bone_names: list[str]
    faces: np.ndarray
    masses: np.ndarray
    scale_aligned: bool = False
    n_training: int = 0
    synthetic: bool = False
    _cache: dict = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self) -> None:
        self.mean = np.ascontiguousarray(self.mean, dtype=float).reshape(-1, 3)
        n = len(self.mean)
        self.modes = np.ascontiguousarray(self.modes, dtype=float).reshape(-1, 3 * n)
        self.sigma = np.asarray(self.sigma, dtype=float).ravel()
        self.explained_variance_ratio = np.asarray(
            self.explained_variance_ratio, dtype=float
        ).ravel()
        self.vertex_bone = np.ascontiguousarray(self.vertex_bone, dtype=np.int64).ravel()
        self.bone_names = [str(b) for b in self.bone_names]
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int64).reshape(-1, 3)
        self.masses = np.ascontiguousarray(self.masses, dtype=float).ravel()
        self.scale_aligned = bool(self.scale_aligned)
        self.n_training = int(self.n_training)
        self.synthetic = bool(self.synthetic)
        k = len(self.modes)
        if len(self.sigma) != k or len(self.explained_variance_ratio) != k:
            raise ShapeModelError(
                f"shape model has {k} modes but {len(self.sigma)} sigmas and "
                f"{len(self.explained_variance_ratio)} variance ratios: give one per mode"
            )
        if len(self.vertex_bone) != n or len(self.masses) != n:
            raise ShapeModelError(
                f"shape model mean has {n} vertices but vertex_bone has {len(self.vertex_bone)}"
                f" and masses {len(self.masses)}: give one per vertex"
            )
        if n and (self.vertex_bone.min() < 0 or self.vertex_bone.max() >= len(self.bone_names)):
            raise ShapeModelError("shape model vertex_bone labels lie outside bone_names")
        if n and not np.all(self.masses > 0):
            raise ShapeModelError("shape model masses must all be > 0 (they weight the metric)")

    # ------------------------------------------------------------------ queries
    @property
    def n_vertices(self) -> int:
        return len(self.mean)

    @property
    def n_bones(self) -> int:
        return len(self.bone_names)

    @property
    def n_modes(self) -> int:
        return len(self.modes)

    @property
    def weights(self) -> np.ndarray:
        """Normalised metric weights ``w_i = m_i / Σ m`` (N,)."""
        return self.masses / self.masses.sum()

    def mode(self, k: int) -> np.ndarray:
        """Mode ``φ_k`` as an (N, 3) displacement field (unit W-norm)."""
        return self.modes[k].reshape(-1, 3)

    # ------------------------------------------------------------------ files
    def save(self, path: str | Path) -> Path:
        """Write the model to ``path`` (the ``.npz`` format of the module docstring)."""
        path = Path(path)
        header = {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "units": "mm",
            "metric": "area-weighted",
            "scale_aligned": self.scale_aligned,
            "n_training": self.n_training,
            "synthetic": self.synthetic,
            "bone_names": self.bone_names,
            "n_vertices": self.n_vertices,
            "n_modes": self.n_modes,
        }
        arrays = {name: getattr(self, name) for name in _ARRAYS}
        with open(path, "wb") as fh:  # a file object: np.savez must not append ".npz"
            np.savez(fh, header=np.array(json.dumps(header)), **arrays)
        return path

    @classmethod
    def load(cls, path: str | Path) -> ShapeModel:
        """Read a model written by :meth:`save`; a wrong file raises :class:`ShapeModelError`."""
        path = Path(path)
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise ShapeModelError(
                f"cannot read shape model {str(path)!r}: {exc.strerror}"
            ) from None
        if not zipfile.is_zipfile(io.BytesIO(data)):
            raise ShapeModelError(
                f"{str(path)!r} is not a skelmorph shape model (.npz written by ShapeModel.save)"
            )
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as npz:
                contents = {k: npz[k] for k in npz.files}
        except Exception as exc:  # noqa: BLE001 - any decoding failure is a bad file
            raise ShapeModelError(
                f"{str(path)!r} is a damaged shape model archive ({type(exc).__name__}); "
                "write it again with ShapeModel.save"
            ) from None
        if "header" not in contents:
            raise ShapeModelError(
                f"{str(path)!r} has no skelmorph header: it is not a shape model written by "
                "ShapeModel.save"
            )
        try:
            header = json.loads(str(contents["header"]))
        except (json.JSONDecodeError, TypeError):
            raise ShapeModelError(f"{str(path)!r}: the shape model header is not JSON") from None
        if not isinstance(header, dict) or header.get("format") != FORMAT_NAME:
            got = header.get("format") if isinstance(header, dict) else None
            raise ShapeModelError(
                f"{str(path)!r} holds format {got!r}, not {FORMAT_NAME!r}: load it with the "
                "reader of that format"
            )
        version = header.get("version")
        if not isinstance(version, int) or version > FORMAT_VERSION or version < 1:
            raise ShapeModelError(
                f"{str(path)!r} is shape model version {version!r}; this skelmorph reads "
                f"versions 1..{FORMAT_VERSION}: upgrade skelmorph"
            )
        if header.get("units") != "mm":
            raise ShapeModelError(
                f"{str(path)!r} is in units {header.get('units')!r}; shape models are in mm"
            )
        missing = [k for k in _ARRAYS if k not in contents]
        if missing:
            raise ShapeModelError(
                f"{str(path)!r} lacks the arrays {', '.join(missing)}: write it again with "
                "ShapeModel.save"
            )
        try:
            return cls(
                **{k: contents[k] for k in _ARRAYS},
                bone_names=list(header["bone_names"]),
                scale_aligned=bool(header["scale_aligned"]),
                n_training=int(header["n_training"]),
                synthetic=bool(header["synthetic"]),
            )
        except KeyError as exc:
            raise ShapeModelError(f"{str(path)!r}: the header lacks {exc.args[0]!r}") from None
        except ValueError as exc:
            if isinstance(exc, ShapeModelError):
                raise ShapeModelError(f"{str(path)!r}: {exc}") from None
            raise ShapeModelError(
                f"{str(path)!r}: inconsistent array shapes in the shape model ({exc})"
            ) from None


# ---------------------------------------------------------------------------- alignment
class _BoneAligner:
    """Precomputed per-bone alignment onto a fixed reference shape ``M`` (mm).

    ``align(P)`` returns the per-bone rotation ``R_b``, scale ``s_b`` and centroids that
    map bone ``b`` of ``P`` onto ``M``: ``x = s_b R_b (P - P̄_b) + M̄_b``.

    All per-bone moments come from one sparse product ``S @ P`` with ``S`` of shape
    (4B, N): row ``b`` holds ``w_i`` (so ``Σ_b w P``) and row ``B + 3b + a`` holds
    ``w_i M̃_ia`` (so ``H_b = Σ_b w M̃ Pᵀ``, which equals ``Σ w M̃ P̃ᵀ`` since
    ``Σ_b w M̃ = 0``).
    """

    def __init__(
        self, reference: np.ndarray, vertex_bone: np.ndarray, weights: np.ndarray, n_bones: int
    ) -> None:
        n = len(reference)
        self.vertex_bone = np.ascontiguousarray(vertex_bone, dtype=np.int64)
        self.n_bones = n_bones
        cols = np.arange(n)
        G = sp.csr_matrix((weights, (vertex_bone, cols)), shape=(n_bones, n))
        self.bone_weight = np.bincount(vertex_bone, weights=weights, minlength=n_bones)
        if np.any(self.bone_weight <= 0):
            raise ShapeModelError("a bone has no vertices (or zero mass): every bone needs some")
        self.centroid = (G @ reference) / self.bone_weight[:, None]
        self.centred = reference - self.centroid[vertex_bone]
        self.size2 = G @ np.einsum("ij,ij->i", self.centred, self.centred)
        rows = np.concatenate([vertex_bone] + [n_bones + 3 * vertex_bone + a for a in range(3)])
        vals = np.concatenate([weights] + [weights * self.centred[:, a] for a in range(3)])
        self.S = sp.csr_matrix((vals, (rows, np.tile(cols, 4))), shape=(4 * n_bones, n))

    def align(self, P: np.ndarray, scale: bool):
        nb = self.n_bones
        moments = self.S @ P
        cP = moments[:nb] / self.bone_weight[:, None]
        R, trace = _polar_rotations(moments[nb:].reshape(nb, 3, 3))
        if scale:
            with np.errstate(divide="ignore", invalid="ignore"):
                s = np.where(trace > 0, self.size2 / trace, 1.0)
        else:
            s = np.ones(nb)
        return R, s, cP

    def apply(self, P: np.ndarray, R: np.ndarray, s: np.ndarray, cP: np.ndarray) -> np.ndarray:
        """``s_b R_b (P - P̄_b) + M̄_b`` per vertex."""
        return transform_points(P, self.vertex_bone, R * s[:, None, None], cP, self.centroid)

    def unapply(self, X: np.ndarray, R: np.ndarray, s: np.ndarray, cP: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`apply`: ``R_bᵀ (X - M̄_b) / s_b + P̄_b``."""
        A = np.swapaxes(R, 1, 2) / s[:, None, None]
        return transform_points(X, self.vertex_bone, A, self.centroid, cP)


@njit(cache=True)
def _transform_points_kernel(P, vertex_bone, A, before, after, out):  # pragma: no cover
    for i in range(P.shape[0]):
        b = vertex_bone[i]
        x0 = P[i, 0] - before[b, 0]
        x1 = P[i, 1] - before[b, 1]
        x2 = P[i, 2] - before[b, 2]
        for r in range(3):
            out[i, r] = A[b, r, 0] * x0 + A[b, r, 1] * x1 + A[b, r, 2] * x2 + after[b, r]


def transform_points(
    P: np.ndarray, vertex_bone: np.ndarray, A: np.ndarray, before: np.ndarray, after: np.ndarray
) -> np.ndarray:
    """Per-bone affine map ``out_i = A_b (p_i - before_b) + after_b``, ``b = b(i)`` (numba).

    ``P`` (N, 3), ``vertex_bone`` (N,) int64, ``A`` (B, 3, 3), ``before``/``after`` (B, 3).
    """
    out = np.empty((len(P), 3))
    _transform_points_kernel(
        np.ascontiguousarray(P, dtype=float),
        np.ascontiguousarray(vertex_bone, dtype=np.int64),
        np.ascontiguousarray(A, dtype=float),
        np.ascontiguousarray(before, dtype=float),
        np.ascontiguousarray(after, dtype=float),
        out,
    )
    return out


def transform_points_reference(P, vertex_bone, A, before, after) -> np.ndarray:
    """Slow reference of :func:`transform_points` (gathered matrices, einsum)."""
    vb = np.asarray(vertex_bone)
    return np.einsum("nij,nj->ni", A[vb], P - before[vb]) + after[vb]


def _polar_rotations(H: np.ndarray):
    """Rotations ``R_b`` maximising ``tr(R_bᵀ H_b)`` (det +1, never a reflection) and that
    maximum, batched over ``H`` (B, 3, 3)."""
    R = polar_rotation(H)
    return R, np.einsum("bij,bij->b", R, H)


def _aligner(model: ShapeModel) -> _BoneAligner:
    al = model._cache.get("aligner")
    if al is None:
        al = _BoneAligner(model.mean, model.vertex_bone, model.weights, model.n_bones)
        model._cache["aligner"] = al
    return al


def align_to_mean(model: ShapeModel, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each bone of ``positions`` (N, 3, mm) rigidly aligned onto the model's mean.

    Returns ``(aligned (N, 3), transforms (B, 4, 4))`` with ``aligned_i = T_{b(i)} p_i``
    (a similarity when ``model.scale_aligned``).
    """
    P = _check_positions(model, positions)
    al = _aligner(model)
    R, s, cP = al.align(P, model.scale_aligned)
    T = np.zeros((model.n_bones, 4, 4))
    T[:, :3, :3] = R * s[:, None, None]
    T[:, :3, 3] = al.centroid - np.einsum("bij,bj->bi", T[:, :3, :3], cP)
    T[:, 3, 3] = 1.0
    return al.apply(P, R, s, cP), T


# ---------------------------------------------------------------------------- build
def _instance_positions(instances, template: Template | None):
    if isinstance(instances, np.ndarray) and instances.ndim == 3:
        instances = list(instances)
    instances = list(instances)
    if len(instances) < 2:
        raise ShapeModelError(
            f"a shape model needs at least 2 training instances, got {len(instances)}: "
            "register the template to more subjects (or use scaling_model)"
        )
    if template is None:
        if isinstance(instances[0], Template):
            template = instances[0]
        else:
            raise ShapeModelError(
                "build_shape_model got arrays without template=: pass the template they are "
                "instances of (it gives the bone labels and vertex masses)"
            )
    arrays = []
    for k, inst in enumerate(instances):
        p = inst.current if isinstance(inst, Template) else inst
        p = np.asarray(p, dtype=float)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ShapeModelError(
                f"training instance {k} has shape {p.shape}; give (N, 3) vertex positions in mm"
            )
        if len(p) != template.n_vertices:
            raise ShapeModelError(
                f"training instance {k} has {len(p)} vertices but the template has "
                f"{template.n_vertices}: instances must be registrations of the same template"
            )
        if not np.all(np.isfinite(p)):
            raise ShapeModelError(f"training instance {k} has non-finite (NaN/inf) coordinates")
        arrays.append(p)
    return np.stack(arrays), template


def build_shape_model(
    instances: Sequence[np.ndarray] | Sequence[Template],
    template: Template | None = None,
    *,
    scale: bool = False,
    n_modes: int | None = None,
    max_procrustes_iterations: int = 10,
    weighted: bool = True,
    tolerance: float = 1e-10,
) -> ShapeModel:
    """PCA shape model of registered instances of one template, pose removed per bone.

    Parameters
    ----------
    instances : sequence of (N, 3) arrays (mm) or of Templates (their ``current``)
        Registrations of ``template`` to the training subjects (same vertices).
    template : Template, optional
        Gives bone labels, triangles and vertex masses, and fixes the gauge: the mean's
        bones are aligned onto the template's rest bones. Default: the first instance
        (when the instances are Templates).
    scale : bool
        Also remove each bone's scale (tangent-space Procrustes, see module docstring).
        The mean's bone sizes are then the instances' RMS sizes.
    n_modes : int, optional
        Keep the first modes only; default all with non-zero variance (<= S - 1).
    max_procrustes_iterations : int
        Generalised Procrustes iterations: align all instances per bone to the current
        mean, average, re-gauge; stop when the mean moves less than ``tolerance`` (mm,
        area-weighted RMS) or after this many.
    weighted : bool
        Area-weighted metric (default); ``False`` uses equal vertex masses.

    Returns
    -------
    ShapeModel
        ``mean`` is the Procrustes mean; the modes come from the SVD of the centred,
        ``sqrt(w)``-weighted stack of the aligned instances (S x 3N).
    """
    X, template = _instance_positions(instances, template)
    n_inst, n = X.shape[:2]
    template_masses = template.vertex_masses()
    masses = template_masses if weighted else np.ones(n)
    w = masses / masses.sum()
    vb, nb = template.vertex_bone, template.n_bones

    gauge = _BoneAligner(template.rest, vb, w, nb)
    if scale:
        sizes = np.stack([_BoneAligner(x, vb, w, nb).size2 for x in X])
        target_size2 = sizes.mean(axis=0)
    mean = template.rest.copy()
    for _ in range(max(1, int(max_procrustes_iterations))):
        al = _BoneAligner(mean, vb, w, nb)
        aligned = np.stack([al.apply(x, *al.align(x, scale)) for x in X])
        new = aligned.mean(axis=0)
        R, _, cP = gauge.align(new, False)  # re-gauge: rigid onto the template's rest bones
        new = gauge.apply(new, R, np.ones(nb), cP)
        if scale:
            g = _BoneAligner(new, vb, w, nb)
            factor = np.sqrt(target_size2 / g.size2)
            new = g.centred * factor[vb, None] + g.centroid[vb]
        change = np.sqrt(np.sum(w * np.sum((new - mean) ** 2, axis=1)))
        mean = new
        if change < tolerance:
            break
    # Final alignment onto the final mean: the residuals then satisfy the alignment's
    # (linear) optimality conditions with respect to exactly this mean.
    al = _BoneAligner(mean, vb, w, nb)
    aligned = np.stack([al.apply(x, *al.align(x, scale)) for x in X])
    D = (aligned - mean).reshape(n_inst, 3 * n)
    D -= D.mean(axis=0)
    sqrt_w = np.repeat(np.sqrt(w), 3)
    _, sv, Vt = np.linalg.svd(D * sqrt_w, full_matrices=False)
    var = sv**2 / (n_inst - 1)
    total = var.sum()
    # Modes with (numerically) zero variance carry no information: drop them.
    k = int(np.sum(sv > sv[0] * 1e-9)) if len(sv) and sv[0] > 0 else 0
    if n_modes is not None:
        if n_modes < 0:
            raise ShapeModelError(f"n_modes must be >= 0, got {n_modes}")
        k = min(k, int(n_modes))
    modes = Vt[:k] / sqrt_w
    # A fixed sign per mode (largest-magnitude component positive) for reproducible files.
    if k:
        modes *= np.sign(modes[np.arange(k), np.argmax(np.abs(modes), axis=1)])[:, None]
    return ShapeModel(
        mean=mean,
        modes=modes,
        sigma=np.sqrt(var[:k]),
        explained_variance_ratio=var[:k] / total if total > 0 else np.zeros(k),
        vertex_bone=vb,
        bone_names=template.bone_names,
        faces=template.faces,
        masses=masses,
        scale_aligned=scale,
        n_training=n_inst,
        synthetic=False,
    )


def scaling_model(template: Template, sigma: float = 0.05) -> ShapeModel:
    """A one-mode synthetic model: the whole skeleton scaled, for too few subjects.

    The mean is the template's rest shape ``xr``; the single mode scales it about its
    centroid. In per-bone aligned coordinates (the model's space) each bone's centroid is
    fixed, so "the skeleton scaled about its centroid" becomes *every bone scaled about its
    own centroid by one common factor*: the two differ only by per-bone translations,
    which per-bone alignment removes (and which :func:`project` restores from the data, so
    the bones stay where the target puts them). So ``φ ∝ xr_i - x̄r_{b(i)}``, normalised
    to unit W-norm.

    ``sigma`` is relative: a one-standard-deviation excursion scales the bones by
    ``1 ± sigma`` (default 5%), so ``model.sigma = sigma * ||xr - x̄r_b||_W`` (mm).
    With the default clamp of 3σ, projection allows bones 15% larger or smaller.
    """
    if not (np.isfinite(sigma) and sigma > 0):
        raise ShapeModelError(f"scaling_model sigma must be a positive fraction, got {sigma!r}")
    masses = template.vertex_masses()
    w = masses / masses.sum()
    al = _BoneAligner(template.rest, template.vertex_bone, w, template.n_bones)
    size = float(np.sqrt(al.size2.sum()))
    if size <= 0:
        raise ShapeModelError("scaling_model: the template's bones have no extent")
    return ShapeModel(
        mean=template.rest.copy(),
        modes=(al.centred / size).reshape(1, -1),
        sigma=np.array([sigma * size]),
        explained_variance_ratio=np.array([1.0]),
        vertex_bone=template.vertex_bone,
        bone_names=template.bone_names,
        faces=template.faces,
        masses=masses,
        scale_aligned=False,
        n_training=0,
        synthetic=True,
    )


# ---------------------------------------------------------------------------- use
def _check_positions(model: ShapeModel, positions) -> np.ndarray:
    P = np.asarray(positions, dtype=float)
    if P.shape != (model.n_vertices, 3):
        raise ShapeModelError(
            f"positions have shape {P.shape}; this shape model needs ({model.n_vertices}, 3) "
            "vertex positions of its template (mm)"
        )
    return P


def _n_modes(model: ShapeModel, n_modes: int | None) -> int:
    if n_modes is None:
        return model.n_modes
    k = int(n_modes)
    if k < 0 or k > model.n_modes:
        raise ShapeModelError(f"n_modes={n_modes} is outside 0..{model.n_modes} (the model's)")
    return k


def _projector(model: ShapeModel, k: int):
    key = ("projector", k)
    pr = model._cache.get(key)
    if pr is None:
        w3 = np.repeat(model.weights, 3)
        modes = model.modes[:k]
        pr = (modes, modes * w3, model.sigma[:k])
        model._cache[key] = pr
    return pr


def scores(model: ShapeModel, positions: np.ndarray, n_modes: int | None = None) -> np.ndarray:
    """Mode scores ``a_k = <φ_k, T(P) - mean>_W`` (mm) of ``positions`` after per-bone alignment.

    Divide by ``model.sigma`` for coefficients in standard deviations.
    """
    k = _n_modes(model, n_modes)
    aligned, _ = align_to_mean(model, positions)
    _, modes_w, _ = _projector(model, k)
    return modes_w @ (aligned - model.mean).ravel()


def project(
    model: ShapeModel, positions: np.ndarray, *, n_modes: int | None = None, clamp: float = 3.0
) -> np.ndarray:
    """The closest model shape to ``positions``, put back in their per-bone poses (mm).

    1. align each bone of ``P`` to the mean: ``x_i = s_b R_b (p_i - p̄_b) + m̄_b``;
    2. scores ``a_k = <φ_k, x - mean>_W`` of the first ``n_modes`` modes, clamped to
       ``±clamp σ_k``;
    3. rebuild ``y = mean + Σ a_k φ_k``;
    4. map each bone back: ``p'_i = R_bᵀ (y_i - m̄_b) / s_b + p̄_b``.

    ``clamp=np.inf`` disables clamping. Shapes of the model's span (in any per-bone
    pose) come back unchanged.
    """
    P = _check_positions(model, positions)
    k = _n_modes(model, n_modes)
    al = _aligner(model)
    R, s, cP = al.align(P, model.scale_aligned)
    modes, modes_w, sigma = _projector(model, k)
    bound = clamp * sigma if np.isfinite(clamp) else np.full(k, np.inf)
    out = np.empty((len(P), 3))
    _project_kernel(
        np.ascontiguousarray(P),
        al.vertex_bone,
        R * s[:, None, None],
        cP,
        al.centred,
        modes,
        modes_w,
        -bound,
        bound,
        np.ascontiguousarray(np.swapaxes(R, 1, 2) / s[:, None, None]),
        out,
    )
    return out


def regularised_goals(model: ShapeModel, goals: np.ndarray, *, modes: int = 0,
                      clamp: float = 3.0, weight: float = 1.0) -> np.ndarray:
    """Registration goals (N, 3) mm regularised by the shape model (``[statistics]``):
    ``(1 - weight) goals + weight project(goals)`` on the first ``modes`` modes (0: all),
    scores clamped to ``+-clamp`` sigma (:func:`project`)."""
    proj = project(model, goals, n_modes=int(modes) or None, clamp=float(clamp))
    w = float(weight)
    return proj if w >= 1.0 else (1.0 - w) * goals + w * proj


@njit(cache=True, fastmath=True)
def _project_kernel(
    P, vertex_bone, A, cP, centred, modes, modes_w, lo, hi, A_inv, out
):  # pragma: no cover - compiled; tested against project_reference
    """Steps 1-4 of :func:`project` after the per-bone fit, in one pass (no BLAS threads).

    ``d = A_b (p - p̄_b) - M̃`` (aligned minus mean), ``a = clip(modes_w d)``,
    ``y - m̄_b = M̃ + Σ a_k φ_k``, ``out = A_inv_b (y - m̄_b) + p̄_b``.
    """
    n = P.shape[0]
    n_modes = modes.shape[0]
    d = np.empty(3 * n)
    for i in range(n):
        b = vertex_bone[i]
        x0 = P[i, 0] - cP[b, 0]
        x1 = P[i, 1] - cP[b, 1]
        x2 = P[i, 2] - cP[b, 2]
        for r in range(3):
            d[3 * i + r] = A[b, r, 0] * x0 + A[b, r, 1] * x1 + A[b, r, 2] * x2 - centred[i, r]
    a = np.empty(n_modes)
    for k in range(n_modes):
        acc = 0.0
        for j in range(3 * n):
            acc += modes_w[k, j] * d[j]
        a[k] = min(max(acc, lo[k]), hi[k])
    y = np.empty(3 * n)
    for i in range(n):
        for r in range(3):
            y[3 * i + r] = centred[i, r]
    for k in range(n_modes):
        ak = a[k]
        for j in range(3 * n):
            y[j] += ak * modes[k, j]
    for i in range(n):
        b = vertex_bone[i]
        y0 = y[3 * i]
        y1 = y[3 * i + 1]
        y2 = y[3 * i + 2]
        for r in range(3):
            out[i, r] = A_inv[b, r, 0] * y0 + A_inv[b, r, 1] * y1 + A_inv[b, r, 2] * y2 + cP[b, r]


def project_reference(
    model: ShapeModel, positions: np.ndarray, n_modes: int | None = None, clamp: float = 3.0
) -> np.ndarray:
    """Slow, obviously correct :func:`project` (a loop over bones, plain Kabsch)."""
    from .geometry.rigid import apply, kabsch

    P = np.asarray(positions, dtype=float)
    k = model.n_modes if n_modes is None else n_modes
    w = model.weights
    X = np.empty_like(P)
    transforms = []
    for b in range(model.n_bones):
        idx = np.flatnonzero(model.vertex_bone == b)
        T = kabsch(P[idx], model.mean[idx], w[idx])
        if model.scale_aligned:
            m_c = model.mean[idx] - np.average(model.mean[idx], axis=0, weights=w[idx])
            q = apply(T, P[idx])
            q_c = q - np.average(q, axis=0, weights=w[idx])
            s = np.sum(w[idx, None] * m_c * m_c) / np.sum(w[idx, None] * m_c * q_c)
            c = np.average(model.mean[idx], axis=0, weights=w[idx])
            S = np.eye(4)
            S[:3, :3] *= s
            S[:3, 3] = c - s * c
            T = S @ T
        X[idx] = apply(T, P[idx])
        transforms.append((idx, T))
    d = (X - model.mean).ravel()
    Y = model.mean.ravel().copy()
    for j in range(k):
        phi = model.modes[j]
        a = float(np.sum(np.repeat(w, 3) * phi * d))
        a = min(max(a, -clamp * model.sigma[j]), clamp * model.sigma[j])
        Y += a * phi
    Y = Y.reshape(-1, 3)
    out = np.empty_like(P)
    for idx, T in transforms:
        out[idx] = apply(np.linalg.inv(T), Y[idx])
    return out


def synthesise(model: ShapeModel, coefficients: Sequence[float]) -> np.ndarray:
    """``mean + Σ c_k σ_k φ_k`` (N, 3, mm), in the mean's per-bone gauge.

    ``coefficients`` are in standard deviations, for the first ``len(coefficients)``
    modes (the rest are 0); extrapolation (``|c| > 3``) is allowed.
    """
    c = np.asarray(coefficients, dtype=float).ravel()
    if len(c) > model.n_modes:
        raise ShapeModelError(
            f"{len(c)} coefficients given but the model has {model.n_modes} modes"
        )
    if not np.all(np.isfinite(c)):
        raise ShapeModelError("synthesis coefficients must be finite numbers (in sigmas)")
    k = len(c)
    return model.mean + ((c * model.sigma[:k]) @ model.modes[:k]).reshape(-1, 3)


def reconstruction_error(
    model: ShapeModel, positions: np.ndarray, n_modes: int | None, *, clamp: float = np.inf
) -> np.ndarray:
    """Per-bone mean distance (mm, area-weighted) between ``positions`` and their projection.

    For leave-one-out studies: build the model without a subject, then measure how well
    its first ``n_modes`` modes rebuild that subject's bones (pose excluded: the
    projection keeps each bone's pose). Returns shape (B,).
    """
    P = _check_positions(model, positions)
    Q = project(model, P, n_modes=n_modes, clamp=clamp)
    dist = np.linalg.norm(Q - P, axis=1)
    m = model.masses
    num = np.bincount(model.vertex_bone, weights=m * dist, minlength=model.n_bones)
    den = np.bincount(model.vertex_bone, weights=m, minlength=model.n_bones)
    return num / den


# ---------------------------------------------------------------------------- pictures
def pose_like_template(
    model: ShapeModel, template: Template, shapes: Sequence[np.ndarray]
) -> list[np.ndarray]:
    """Put model-space shapes (N, 3, mm) in the template's rest pose, joints connected.

    1. Each bone is moved by the rigid transform that takes the model's *mean* bone onto
       the template's rest bone (one transform per bone, the same for every shape).
    2. When the template has joints, the shape's joint frames are carried from the
       template (:func:`skelmorph.frames.carry_frames`), and forward kinematics from the
       root re-places every bone so that each tree joint's transform ``pT⁻¹ cT`` equals the
       template's rest one: a longer bone pushes its children out, as in the paper's
       "kept in the same pose using forward kinematics".

    So all shapes share one pose and differ only by shape.
    """
    from .geometry.rigid import kabsch

    w = model.weights
    first = [np.empty_like(np.asarray(s, dtype=float)) for s in shapes]
    for b in range(model.n_bones):
        idx = np.flatnonzero(model.vertex_bone == b)
        T = kabsch(model.mean[idx], template.rest[idx], w[idx])
        for s, o in zip(shapes, first, strict=True):
            o[idx] = np.asarray(s)[idx] @ T[:3, :3].T + T[:3, 3]
    if not template.joints:
        return first
    from .frames import carry_frames
    from .geometry.rotations import matrix_to_rotvec
    from .skeleton import forward_kinematics, posed_positions

    def joint_transforms(frames) -> np.ndarray:
        Fp = np.stack([frames[j.parent_frame] for j in template.joints])
        Fc = np.stack([frames[j.child_frame] for j in template.joints])
        return np.linalg.inv(Fp) @ Fc

    J_template = joint_transforms({k: f.matrix for k, f in template.frames.items()})
    out = []
    for shape in first:
        moved = template.copy()
        moved.rest = shape
        moved.current = shape.copy()
        carried = carry_frames(template, shape)
        for name, M in carried.items():
            moved.frames[name].matrix = M
        J_shape = joint_transforms({k: f.matrix for k, f in moved.frames.items()})
        delta = np.linalg.inv(J_shape) @ J_template
        T = forward_kinematics(moved, matrix_to_rotvec(delta[:, :3, :3]), delta[:, :3, 3])
        out.append(posed_positions(moved, T))
    return out


def render_modes(
    model: ShapeModel,
    template: Template,
    path: str | Path,
    *,
    modes: int = 3,
    extent: float = 3.0,
    dpi: int = 110,
) -> Path:
    """A PNG grid: one row per mode, columns ``-extent σ``, mean, ``+extent σ``.

    All shapes are shown in the template's rest pose (:func:`pose_like_template`: per-bone
    placement, then forward kinematics so joints stay connected), in one fixed
    orthographic view (along the mean's thinnest principal axis, triangles painted back
    to front, Lambert-shaded). Colour: each vertex's shape change from the mean in model
    space (mm), so placement along the kinematic chain does not colour the far bones.
    Minimal matplotlib (2D polygons); returns ``path``.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    if template.n_vertices != model.n_vertices:
        raise ShapeModelError(
            f"template has {template.n_vertices} vertices, the model {model.n_vertices}: "
            "render with the template the model was built from"
        )
    n_rows = min(int(modes), model.n_modes)
    if n_rows < 1:
        raise ShapeModelError("render_modes: the model has no modes to show")
    rows = []
    for k in range(n_rows):
        c = np.zeros(k + 1)
        c[k] = -extent
        lo = synthesise(model, c)
        c[k] = extent
        hi = synthesise(model, c)
        rows.append([lo, model.mean, hi])
    flat = pose_like_template(model, template, [s for r in rows for s in r])
    posed = [flat[3 * i : 3 * i + 3] for i in range(n_rows)]
    change = [[np.linalg.norm(s - model.mean, axis=1) for s in r] for r in rows]
    vmax = max(float(c.max()) for r in change for c in r) or 1.0

    ref = posed[0][1]
    centre = ref.mean(axis=0)
    _, _, axes = np.linalg.svd(ref - centre, full_matrices=False)
    views = [[(s - centre) @ axes.T for s in r] for r in posed]
    allq = np.concatenate([q for r in views for q in r])
    lo_xy, hi_xy = allq[:, :2].min(axis=0), allq[:, :2].max(axis=0)
    pad = 0.04 * float((hi_xy - lo_xy).max())
    lo_xy, hi_xy = lo_xy - pad, hi_xy + pad
    aspect = float((hi_xy[1] - lo_xy[1]) / (hi_xy[0] - lo_xy[0]))
    panel_w = 4.0
    panel_h = max(1.2, panel_w * aspect) + 0.45
    cmap = plt.get_cmap("viridis")
    faces = model.faces
    fig, grid = plt.subplots(n_rows, 3, figsize=(3 * panel_w, n_rows * panel_h), squeeze=False)
    for i in range(n_rows):
        for j in range(3):
            ax = grid[i, j]
            tri = views[i][j][faces]
            normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            nn = np.linalg.norm(normal, axis=1)
            shade = 0.35 + 0.65 * np.abs(normal[:, 2]) / np.where(nn > 0, nn, 1.0)
            colour = cmap(change[i][j][faces].mean(axis=1) / vmax)[:, :3] * shade[:, None]
            order = np.argsort(tri[:, :, 2].mean(axis=1))  # far (low) first
            ax.add_collection(
                PolyCollection(
                    tri[order, :, :2],
                    facecolors=colour[order],
                    edgecolors="none",
                    antialiased=False,
                )
            )
            ax.set_xlim(lo_xy[0], hi_xy[0])
            ax.set_ylim(lo_xy[1], hi_xy[1])
            ax.set_aspect("equal")
            ax.set_axis_off()
            if j == 1:
                title = f"mode {i + 1}: mean (σ = {model.sigma[i]:.3g} mm)"
            else:
                title = f"mode {i + 1}: {'-' if j == 0 else '+'}{extent:g}σ"
            ax.set_title(title, fontsize=9)
    kind = "synthetic" if model.synthetic else f"{model.n_training} instances"
    fig.suptitle(
        f"shape modes ({kind}), template rest pose; colour: shape change from the "
        f"mean, 0 to {vmax:.3g} mm",
        fontsize=10,
    )
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------- comparing spans
def without_bone_motion(fields: np.ndarray, positions: np.ndarray, vertex_bone: np.ndarray,
                        weights: np.ndarray, *, scale: bool = False) -> np.ndarray:
    """Displacement fields with each bone's infinitesimal rigid motion removed (mm).

    Per bone ``b`` the W-weighted least-squares ``t + ω × (x - x̄_b)`` (plus
    ``λ (x - x̄_b)`` with ``scale=True``) is subtracted from every field: what is left
    is what per-bone Procrustes alignment keeps, to first order. So the span of a shape
    model's modes is comparable with that of the fields that generated its training set.
    ``fields`` (K, N, 3) or (N, 3); ``positions`` (N, 3) where the fields act.
    """
    g = np.asarray(fields, dtype=float)
    single = g.ndim == 2
    g = g.reshape(-1, *np.shape(positions))
    x = np.asarray(positions, dtype=float)
    w = np.asarray(weights, dtype=float)
    out = g.copy()
    for b in np.unique(vertex_bone):  # a loop over bones; each bone is vectorised
        idx = np.flatnonzero(vertex_bone == b)
        wb = w[idx] / w[idx].sum()
        r = x[idx] - wb @ x[idx]
        # basis of the bone's motions, each (n, 3): translations, rotations (, scaling)
        basis = [np.broadcast_to(e, r.shape) for e in np.eye(3)]
        basis += [np.cross(e, r) for e in np.eye(3)]
        if scale:
            basis.append(r)
        A = np.stack([m.ravel() for m in basis], axis=1)  # (3n, 6|7)
        sw = np.repeat(np.sqrt(wb), 3)[:, None]
        Aw = A * sw
        rhs = g[:, idx].reshape(len(g), -1).T * sw  # (3n, K)
        coef, *_ = np.linalg.lstsq(Aw, rhs, rcond=None)
        out[:, idx] -= (A @ coef).T.reshape(len(g), -1, 3)
    return out[0] if single else out


def principal_angles(a: np.ndarray, b: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Principal angles (degrees, ascending) between the spans of two sets of fields.

    ``a`` (Ka, N, 3) or (Ka, 3N), ``b`` (Kb, ...): displacement fields (e.g. a shape
    model's modes and the generating modes), compared in the area-weighted metric
    ``<u, v>_W = Σ w_i u_i · v_i`` (``weights`` (N,), normalised here). Returns
    ``min(Ka, Kb)`` angles: 0 where the spans share a direction, 90 where orthogonal.
    """
    w = np.asarray(weights, dtype=float)
    sw = np.repeat(np.sqrt(w / w.sum()), 3)
    A = np.asarray(a, dtype=float).reshape(len(a), -1)
    B = np.asarray(b, dtype=float).reshape(len(b), -1)
    if A.shape[1] != B.shape[1] or A.shape[1] != len(sw):
        raise TemplateError(
            f"principal_angles: fields of {A.shape[1] // 3} and {B.shape[1] // 3} vertices "
            f"with {len(w)} weights: give fields on the same vertices"
        )
    A = A * sw
    B = B * sw
    qa, _ = np.linalg.qr(A.T)
    qb, _ = np.linalg.qr(B.T)
    cos = np.linalg.svd(qa.T @ qb, compute_uv=False)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))

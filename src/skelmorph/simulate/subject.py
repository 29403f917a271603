"""Synthetic subjects from a real template: known ground truth for every vertex.

A subject is made in three steps, each with a seed-driven random draw:

1. **Morphology** on the rest skeleton: a non-uniform scaling along the skeleton's
   principal axes (one factor per axis in ``scale_range``) followed by a smooth
   random displacement field per bone (a sum of Gaussian bumps; see :func:`smooth_field`)
   with no rigid part of its own.
   Frames follow their bones rigidly (:func:`skelmorph.frames.with_positions`).
2. **Pose** by forward kinematics with random joint rotations inside, near or
   beyond the joint limits (see :func:`random_joint_rotvecs`).
3. **Imaging** (``fuse=True``): all bones fused into one unlabelled surface the way
   CT thresholding does (:func:`fuse_surfaces`): the union of the bones is voxelised,
   blurred by a point-spread function, thresholded by marching cubes, smoothed,
   decimated and perturbed by noise along the normals. Touching bones merge.

The ground truth is exact: ``truth_positions`` are the morphed and posed template
vertices, ``truth`` the template carrying them (frames moved with the bones).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage, sparse

from ..frames import with_positions
from ..geometry.rigid import apply, invert, kabsch
from ..limits import active_axes
from ..model import Template, TemplateError

__all__ = [
    "SyntheticSubject",
    "decimate_closed",
    "fuse_surfaces",
    "make_manifold",
    "random_joint_rotvecs",
    "smooth_field",
    "synthetic_subject",
    "taubin_smooth",
    "voxelize",
]

POSE_FRACTIONS = {"within": (0.0, 1.0), "near": (0.8, 1.0), "beyond": (1.0, 1.2)}


@dataclass
class SyntheticSubject:
    """A synthetic target with its ground truth (mm).

    Attributes
    ----------
    target_vertices, target_faces : (M, 3)
        The unlabelled target surface (fused bones, or the posed bones joined when
        ``fuse=False``).
    truth_positions : (N, 3)
        Ground-truth position of every template vertex (morphed, then posed).
    truth : Template
        The template with ``rest = truth_positions`` and its frames moved.
    joint_rotvecs : (J, 3)
        The joint rotation vectors (rad) given to forward kinematics, in the order of
        ``template.joints``, relative to the morphed rest pose (``J = J_rest R(r)``).
    bone_transforms : (B, 4, 4)
        Rest-to-posed rigid transform of every bone of the *morphed* skeleton (the
        forward kinematics output).
    template_transforms : (B, 4, 4)
        Per bone, the mass-weighted rigid fit (Kabsch) from the *template's* rest bone to
        the true bone (``bone_transforms[b] @ K_b``, ``K_b`` the rigid fit of the
        morphology): comparable with a registration's per-bone rigid transforms.
        The true frames are ``truth.frames``: the template's frames carried through the
        morphology with each joint's two frames together (the joints stay at rest), then
        posed by forward kinematics; :meth:`truth_joint_state` gives their joint states.
    params : dict
        Every random draw and setting, plus step timings (s).
    """

    target_vertices: np.ndarray
    target_faces: np.ndarray
    truth_positions: np.ndarray
    truth: Template
    joint_rotvecs: np.ndarray
    bone_transforms: np.ndarray
    template_transforms: np.ndarray | None = None
    params: dict = field(default_factory=dict)

    def truth_joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        """True joint shifts (J, 3) mm and rotation vectors (J, 3) rad: ``J = pT^-1 cT`` of
        ``truth.frames`` (:func:`skelmorph.skeleton.joint_state` with identity transforms)."""
        from ..skeleton import joint_state

        return joint_state(self.truth, np.tile(np.eye(4), (self.truth.n_bones, 1, 1)))

    def truth_bones(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """The true bone surfaces ``{name: (vertices, faces)}`` (for the surface metrics)."""
        return {name: self.truth.bone_mesh(name) for name in self.truth.bone_names}


# ---------------------------------------------------------------------------- morphology
def smooth_field(points: np.ndarray, centres: np.ndarray, widths: np.ndarray,
                 displacements: np.ndarray) -> np.ndarray:
    """Displacement ``d(x) = sum_k a_k exp(-|x - c_k|^2 / (2 s_k^2))`` (mm).

    ``points`` (n, 3), ``centres`` (K, 3), ``widths`` (K,) = ``s_k``, ``displacements``
    (K, 3) = ``a_k``. Its Jacobian is bounded by ``max_k |a_k| / s_k * exp(-1/2)``, so the
    map ``x + d(x)`` never folds when that stays below 1.
    """
    out = np.zeros_like(points, dtype=float)
    for c, s, a in zip(centres, widths, displacements, strict=True):  # K is small (< 100)
        w = np.exp(-np.sum((points - c) ** 2, axis=1) / (2.0 * s * s))
        out += w[:, None] * a
    return out


def _morph(template: Template, rng: np.random.Generator, scale_range: tuple[float, float],
           smooth_amplitude_mm: float, n_bumps_per_bone: int) -> tuple[np.ndarray, dict]:
    """Non-uniform scaling along principal axes, then per-bone smooth bumps (rest, mm).

    Each bone's bumps are a pure change of shape: their rigid part (the mass-weighted
    Kabsch fit of the bone before -> after) is removed, so a bone's rotation is all pose.
    A bump that turned a phalanx by a few degrees would be a joint rotation that the
    ground truth calls shape, which no registration could tell apart.
    """
    rest = template.rest
    masses = template.vertex_masses()
    centroid = rest.mean(axis=0)
    _, _, axes = np.linalg.svd(rest - centroid, full_matrices=False)  # rows: principal axes
    lo, hi = scale_range
    if not (0 < lo <= hi):
        raise TemplateError(f"scale_range must be 0 < low <= high (got {scale_range})")
    scales = rng.uniform(lo, hi, size=3)
    A = axes.T @ np.diag(scales) @ axes
    x = (rest - centroid) @ A.T + centroid
    # Smooth field: bumps centred on each bone, width ~ 0.4 x bone size, amplitude
    # proportional to the bone's size (relative to the median bone size).
    sizes = np.array([np.ptp(x[template.vertex_bone == b], axis=0).max()
                      for b in range(template.n_bones)])
    ref = float(np.median(sizes))
    centres, widths, disp = [], [], []
    for b in range(template.n_bones):
        vid = np.flatnonzero(template.vertex_bone == b)
        pick = rng.choice(vid, size=n_bumps_per_bone, replace=True)
        s = 0.4 * sizes[b]
        amp = smooth_amplitude_mm * sizes[b] / ref
        a = rng.normal(size=(n_bumps_per_bone, 3))
        a *= amp / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)
        # keep the map fold-free: |a| / s * exp(-1/2) <= 0.3
        a *= min(1.0, 0.3 * s / (max(amp, 1e-12) * np.exp(-0.5)))
        before = x[vid]
        after = before + smooth_field(before, x[pick], np.full(n_bumps_per_bone, s), a)
        x[vid] = apply(invert(kabsch(before, after, masses[vid])), after)
        centres.append(x[pick])
        widths.append(s)
        disp.append(a)
    info = {"scales": scales, "scale_axes": axes, "scale_centre": centroid,
            "bump_widths_mm": np.array(widths), "bump_displacements_mm": np.array(disp)}
    return x, info


# ---------------------------------------------------------------------------- pose
def random_joint_rotvecs(template: Template, rng: np.random.Generator,
                         mode: str = "within") -> np.ndarray:
    """Random joint rotation vectors (J, 3) in rad, at a random fraction of the limits.

    Per joint, a vector ``v`` is drawn uniformly in the box ``[-a_k-, a_k+]`` of its
    active axes (the axes that carry a DoF name in ``joint.dofs``; when no joint of the
    template names any DoF, the axes with a maximum above 5 degrees); its
    ellipsoid-octant norm ``e(v) = sqrt(sum_k (v_k / a_k(sign v_k))^2)`` puts ``v / e(v)``
    on the limit surface, and ``r = rho * v / e(v)`` with ``rho`` uniform in
    ``within`` = [0, 1], ``near`` = [0.8, 1], ``beyond`` = [1, 1.2].
    """
    if mode not in POSE_FRACTIONS:
        raise TemplateError(
            f"pose must be one of {', '.join(POSE_FRACTIONS)} or a (J, 3) array (got {mode!r})"
        )
    lo, hi = POSE_FRACTIONS[mode]
    out = np.zeros((len(template.joints), 3))
    for j, (joint, active) in enumerate(zip(template.joints, active_axes(template),
                                            strict=True)):
        ang = joint.limits.angles  # (3, 2): (max+, max-)
        if not active.any():
            continue
        v = np.zeros(3)
        v[active] = rng.uniform(-ang[active, 1], ang[active, 0])
        side = np.where(v >= 0, ang[:, 0], ang[:, 1])
        ok = active & (side > 0)
        e = float(np.sqrt(np.sum((v[ok] / side[ok]) ** 2)))
        if e <= 1e-12:
            continue
        out[j] = rng.uniform(lo, hi) * np.where(ok, v, 0.0) / e
    return out


# ---------------------------------------------------------------------------- imaging
def _parity_occupancy(vertices: np.ndarray, faces: np.ndarray, origin: np.ndarray,
                      h: float, shape: tuple[int, int, int], axis: int) -> np.ndarray:
    """Inside test of voxel centres by ray parity along ``axis`` (bool, ``shape``).

    Voxel ``(i, j, k)`` has centre ``origin + h (i, j, k)``. For every triangle the
    columns (rays parallel to ``axis``) through its projected bounding box are tested
    with 2D edge functions; each crossing at height ``z`` toggles the voxels above it.
    The parity of crossings below a centre is 1 exactly when it is inside a closed mesh.
    """
    u, w = [a for a in range(3) if a != axis]
    tri = vertices[faces]  # (F, 3, 3)
    pu = (tri[:, :, u] - origin[u]) / h
    pw = (tri[:, :, w] - origin[w]) / h
    pz = (tri[:, :, axis] - origin[axis]) / h
    nu, nw, nz = shape[u], shape[w], shape[axis]
    iu0 = np.clip(np.ceil(pu.min(1)).astype(np.int64), 0, nu)
    iu1 = np.clip(np.floor(pu.max(1)).astype(np.int64), -1, nu - 1)
    iw0 = np.clip(np.ceil(pw.min(1)).astype(np.int64), 0, nw)
    iw1 = np.clip(np.floor(pw.max(1)).astype(np.int64), -1, nw - 1)
    cu = np.maximum(iu1 - iu0 + 1, 0)
    cw = np.maximum(iw1 - iw0 + 1, 0)
    count = cu * cw
    keep = count > 0
    toggles = np.zeros(nu * nw * (nz + 1), dtype=np.int32)
    if keep.any():
        t = np.repeat(np.flatnonzero(keep), count[keep])
        start = np.repeat(np.cumsum(count[keep]) - count[keep], count[keep])
        local = np.arange(len(t)) - start
        cu_t = cu[t]
        qu = (iu0[t] + local % cu_t).astype(float)
        qw = (iw0[t] + local // cu_t).astype(float)
        a_u, b_u, c_u = pu[t, 0], pu[t, 1], pu[t, 2]
        a_w, b_w, c_w = pw[t, 0], pw[t, 1], pw[t, 2]
        # edge functions (twice the signed areas of the sub-triangles)
        e0 = (b_u - qu) * (c_w - qw) - (c_u - qu) * (b_w - qw)
        e1 = (c_u - qu) * (a_w - qw) - (a_u - qu) * (c_w - qw)
        e2 = (a_u - qu) * (b_w - qw) - (b_u - qu) * (a_w - qw)
        area = e0 + e1 + e2
        inside = ((e0 > 0) & (e1 > 0) & (e2 > 0)) | ((e0 < 0) & (e1 < 0) & (e2 < 0))
        inside &= area != 0
        e0, e1, e2, area, t = e0[inside], e1[inside], e2[inside], area[inside], t[inside]
        z = (e0 * pz[t, 0] + e1 * pz[t, 1] + e2 * pz[t, 2]) / area
        k = np.clip(np.ceil(z).astype(np.int64), 0, nz)  # first voxel centre above the crossing
        col = qu[inside].astype(np.int64) * nw + qw[inside].astype(np.int64)
        toggles += np.bincount(col * (nz + 1) + k, minlength=len(toggles)).astype(np.int32)
    parity = (np.cumsum(toggles.reshape(nu, nw, nz + 1), axis=2, dtype=np.int32)[:, :, :nz]
              & 1).astype(bool)
    # parity is indexed (u, w, axis): move to (x, y, z)
    return np.moveaxis(parity, (0, 1, 2), (u, w, axis))


def fill_cavities(occupancy: np.ndarray) -> np.ndarray:
    """``occupancy`` with every empty region that does not reach the grid's border filled.

    The same as ``scipy.ndimage.binary_fill_holes`` (6-connected background), by one
    labelling pass of the background instead of its iterated dilation from the border
    (0.06 vs 0.65 s on the demo's grid; ``tests/test_simulate.py`` compares the two)."""
    occ = np.asarray(occupancy, dtype=bool)
    labels, _ = ndimage.label(~occ)
    border = np.concatenate([labels[[0, -1]].ravel(), labels[:, [0, -1]].ravel(),
                             labels[:, :, [0, -1]].ravel()])
    outside = np.zeros(labels.max() + 1, dtype=bool)
    outside[border] = True
    outside[0] = False  # label 0: the occupied voxels
    return ~outside[labels]


def voxelize(meshes: Sequence[tuple[np.ndarray, np.ndarray]], voxel_mm: float, *,
             padding_voxels: int = 3, jitter: float = 0.123456789,
             min_piece_fraction: float = 0.005) -> tuple[np.ndarray, np.ndarray]:
    """Occupancy of the union of closed meshes on a regular grid.

    Each mesh is voxelised in its own bounding box by ray parity along x, y and z; a
    voxel is inside the mesh when at least two of the three rays say so (robust to
    small holes and to rays grazing an edge), and inside the union when it is inside
    any mesh (overlapping bones do not cancel). Pieces of one mesh's occupancy smaller
    than ``min_piece_fraction`` of its largest piece are dropped: they are what parity
    leaves behind at the holes of an open mesh (MyoHand's radius and ulna). Returns
    ``(occupancy (nx, ny, nz) bool, origin (3,))``, voxel ``(i, j, k)`` centred at
    ``origin + voxel_mm * (i, j, k)`` (mm).
    The grid is shifted by ``jitter`` voxels so that centres do not fall on mesh vertices.
    """
    if not meshes:
        raise TemplateError("fuse_surfaces needs at least one (vertices, faces) mesh")
    h = float(voxel_mm)
    if not (h > 0 and np.isfinite(h)):
        raise TemplateError(f"voxel_mm must be a positive number of mm (got {voxel_mm})")
    meshes = [(np.asarray(v, dtype=float).reshape(-1, 3), np.asarray(f, dtype=np.int64)
               .reshape(-1, 3)) for v, f in meshes]
    lo = np.min([v.min(0) for v, _ in meshes], axis=0)
    hi = np.max([v.max(0) for v, _ in meshes], axis=0)
    origin = lo - (padding_voxels - jitter) * h
    shape = tuple(int(s) for s in np.ceil((hi - origin) / h).astype(int) + padding_voxels + 1)
    if np.prod(shape, dtype=float) > 4e8:
        raise TemplateError(
            f"the voxel grid would have {np.prod(shape, dtype=float):.3g} voxels "
            f"({shape}); raise voxel_mm (now {h} mm)"
        )
    occ = np.zeros(shape, dtype=bool)
    for v, f in meshes:
        if len(f) == 0:
            continue
        i0 = np.clip(np.floor((v.min(0) - origin) / h).astype(int) - 1, 0, None)
        i1 = np.minimum(np.ceil((v.max(0) - origin) / h).astype(int) + 2, shape)
        sub_origin = origin + i0 * h
        sub_shape = tuple(int(s) for s in i1 - i0)
        votes = np.zeros(sub_shape, dtype=np.uint8)
        for axis in range(3):
            votes += _parity_occupancy(v, f, sub_origin, h, sub_shape, axis)
        inside = votes >= 2
        if min_piece_fraction > 0:
            labels, n_pieces = ndimage.label(inside)
            if n_pieces > 1:
                size = np.bincount(labels.ravel())
                size[0] = 0
                keep = size >= min_piece_fraction * size.max()
                keep[0] = False
                inside = keep[labels]
        occ[i0[0]:i1[0], i0[1]:i1[1], i0[2]:i1[2]] |= inside
    return occ, origin


def _laplacian_operator(n: int, faces: np.ndarray) -> sparse.csr_matrix:
    """Uniform umbrella averaging operator ``(W x)_i = mean of the neighbours of i``."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.concatenate([e, e[:, ::-1]])
    W = sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    W.data[:] = 1.0  # duplicate edges count once
    deg = np.asarray(W.sum(axis=1)).ravel()
    deg[deg == 0] = 1.0
    return sparse.diags(1.0 / deg) @ W


def taubin_smooth(vertices: np.ndarray, faces: np.ndarray, iterations: int = 10,
                  lam: float = 0.5, mu: float = -0.53) -> np.ndarray:
    """Taubin's lambda|mu smoothing: ``x += lam L x`` then ``x += mu L x``, repeated.

    ``L x = W x - x`` with ``W`` the uniform neighbour average; shrinks noise without
    the volume loss of plain Laplacian smoothing. Returns new vertices (mm).
    """
    x = np.array(vertices, dtype=float)
    if iterations <= 0 or len(faces) == 0:
        return x
    W = _laplacian_operator(len(x), np.asarray(faces))
    for _ in range(int(iterations)):
        x = x + lam * (W @ x - x)
        x = x + mu * (W @ x - x)
    return x


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    from ..geometry.mesh import vertex_normals

    return vertex_normals(vertices, faces)


def _signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Enclosed volume ``sum_f (a . (b x c)) / 6`` (mm^3); > 0 when normals point out."""
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    return float(np.einsum("ij,ij->", a, np.cross(b, c)) / 6.0)


def _face_components(n_vertices: int, faces: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected components of a triangle mesh: ``(count, label per vertex)``."""
    from scipy.sparse.csgraph import connected_components

    i = np.concatenate([faces[:, 0], faces[:, 1]])
    j = np.concatenate([faces[:, 1], faces[:, 2]])
    A = sparse.coo_matrix((np.ones(len(i), dtype=np.int8), (i, j)),
                          shape=(n_vertices, n_vertices))
    return connected_components(A, directed=False)


def _drop_small_components(vertices: np.ndarray, faces: np.ndarray, min_volume_mm3: float
                           ) -> tuple[np.ndarray, np.ndarray]:
    """Remove closed pieces whose enclosed volume is below ``min_volume_mm3`` (mm^3)."""
    n, label = _face_components(len(vertices), faces)
    if n <= 1 or min_volume_mm3 <= 0:
        return vertices, faces
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    fl = label[faces[:, 0]]
    vol = np.bincount(fl, weights=np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0, minlength=n)
    keep = vol >= min_volume_mm3
    return _compact(vertices, faces[keep[fl]])


def _edge_keys(faces: np.ndarray) -> np.ndarray:
    """One int64 per undirected edge of each triangle (3 F,), edge k of face f at k F + f."""
    a = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2]])
    b = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0]])
    n = np.int64(max(int(faces.max()) + 1, 1)) if len(faces) else np.int64(1)
    return np.minimum(a, b) * n + np.maximum(a, b)


def _edge_use_count(faces: np.ndarray) -> np.ndarray:
    """For each of the 3 F edge slots (see :func:`_edge_keys`), how many triangles use it."""
    _, inverse, count = np.unique(_edge_keys(faces), return_inverse=True, return_counts=True)
    return count[inverse]


def _remove_duplicate_faces(faces: np.ndarray) -> np.ndarray:
    """Drop every triangle whose vertex set occurs more than once (back-to-back pairs)."""
    if len(faces) == 0:
        return faces
    key = np.sort(faces, axis=1).astype(np.int64)
    n = np.int64(int(faces.max()) + 1)
    if n < 2_000_000:
        flat = (key[:, 0] * n + key[:, 1]) * n + key[:, 2]
        _, inverse, count = np.unique(flat, return_inverse=True, return_counts=True)
    else:
        _, inverse, count = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return faces[count[inverse.ravel()] == 1]


def _nonmanifold_edge_faces(faces: np.ndarray) -> np.ndarray:
    """Indices of triangles that use an edge shared by more than two triangles."""
    bad = _edge_use_count(faces) > 2
    return np.unique(np.tile(np.arange(len(faces)), 3)[bad])


def _remove_glued_tetrahedra(faces: np.ndarray) -> np.ndarray:
    """Drop the four faces of closed tetrahedra glued into a surface (decimation debris).

    Only triangles on non-manifold edges are examined (a handful), each against the
    set of all triangles: ``(a, b, c)`` belongs to one when some ``d`` closes
    ``{a, b, d}, {b, c, d}, {c, a, d}``.
    """
    suspects = _nonmanifold_edge_faces(faces)
    if len(suspects) == 0:
        return faces
    keys = {tuple(k): i for i, k in enumerate(np.sort(faces, axis=1).tolist())}
    n = int(faces.max()) + 1
    incident = sparse.csr_matrix(
        (np.ones(3 * len(faces), dtype=np.int8),
         (faces.ravel(), np.repeat(np.arange(len(faces)), 3))), shape=(n, len(faces)))
    drop: set[int] = set()
    for f in suspects.tolist():
        a, b, c = faces[f].tolist()
        ring = incident.indices[incident.indptr[a]:incident.indptr[a + 1]]
        others = set(np.unique(faces[ring]).tolist())
        for d in others - {a, b, c}:
            tri = [tuple(sorted(t)) for t in ((a, b, d), (b, c, d), (c, a, d))]
            if all(t in keys for t in tri):
                drop.update([f] + [keys[t] for t in tri])
    if not drop:
        return faces
    return np.delete(faces, sorted(drop), axis=0)


def make_manifold(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unzip non-manifold edges and vertices by duplicating vertices (mm unchanged).

    Decimation can pinch two sheets of a surface together along an edge (an edge used
    by four triangles) or at a vertex. Each directed half-edge ``v -> w`` of a triangle
    is paired with a twin ``w -> v``: the only one on a manifold edge; on a pinched edge,
    the neighbour in angular order around the edge across the solid side (so that each
    solid piece keeps its own surface). Corners of triangles at a vertex that are
    linked through twins form one fan; every fan gets its own copy of the vertex. The
    result is a closed 2-manifold where the input was closed and consistently oriented.
    """
    from scipy.sparse.csgraph import connected_components

    faces = np.asarray(faces, dtype=np.int64)
    nf = len(faces)
    if nf == 0:
        return vertices, faces
    # half-edge h = 3 f + i goes from faces[f, i] to faces[f, (i + 1) % 3]
    src = faces.ravel()
    dst = faces[:, [1, 2, 0]].ravel()
    key_fwd = np.minimum(src, dst) * (len(vertices) + 1) + np.maximum(src, dst)
    order = np.argsort(key_fwd, kind="stable")
    ks = key_fwd[order]
    starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    counts = np.diff(np.r_[starts, len(ks)])
    twin = np.full(3 * nf, -1, dtype=np.int64)
    two = starts[counts == 2]
    h0, h1 = order[two], order[two + 1]
    opposite = src[h0] != src[h1]
    twin[h0[opposite]] = h1[opposite]
    twin[h1[opposite]] = h0[opposite]
    for s0, c in zip(starts[counts > 2], counts[counts > 2], strict=True):
        hs = order[s0:s0 + c]
        a = src[hs[0]]
        b = dst[hs[0]]
        axis = vertices[b] - vertices[a]
        axis /= max(np.linalg.norm(axis), 1e-300)
        ref = np.cross(axis, [1.0, 0.0, 0.0])
        if np.linalg.norm(ref) < 1e-6:
            ref = np.cross(axis, [0.0, 1.0, 0.0])
        ref /= np.linalg.norm(ref)
        ref2 = np.cross(axis, ref)
        apex = vertices[faces[hs // 3, (hs % 3 + 2) % 3]] - vertices[a]
        theta = np.arctan2(apex @ ref2, apex @ ref)
        forward = src[hs] == a  # oriented a -> b: the solid lies at decreasing theta
        ring = np.argsort(theta)
        paired = np.zeros(c, dtype=bool)
        for pos, k in enumerate(ring):
            prev = ring[pos - 1]
            if forward[k] and not forward[prev] and not paired[prev]:
                twin[hs[k]], twin[hs[prev]] = hs[prev], hs[k]
                paired[k] = paired[prev] = True
        # folded leftovers: pair the remaining opposite half-edges in angular order
        rest_f = [k for k in ring if forward[k] and not paired[k]]
        rest_b = [k for k in ring if not forward[k] and not paired[k]]
        for k, m in zip(rest_f, rest_b, strict=False):
            twin[hs[k]], twin[hs[m]] = hs[m], hs[k]
    # corner (f, i) sits at vertex faces[f, i]; half-edge 3f+i leaves it. Its twin
    # g: w -> v ends at v, so the corner of g at v is the one after the twin half-edge.
    has = twin >= 0
    h = np.flatnonzero(has)
    t = twin[h]
    corner_at_v = (t // 3) * 3 + (t % 3 + 1) % 3
    n_corners = 3 * nf
    A = sparse.coo_matrix((np.ones(len(h), dtype=np.int8), (h, corner_at_v)),
                          shape=(n_corners, n_corners))
    _, fan = connected_components(A, directed=False)
    # one new vertex per (fan): all corners of a fan share the same original vertex
    new_index, first = np.unique(fan, return_index=True)
    new_faces = np.searchsorted(new_index, fan).reshape(nf, 3)
    new_vertices = vertices[src[first]]
    return new_vertices, new_faces


def _compact(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop unreferenced vertices and degenerate (repeated-index) triangles."""
    f = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2])
              & (faces[:, 2] != faces[:, 0])]
    used = np.unique(f)
    remap = np.full(len(vertices), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return vertices[used], remap[f]


def _open_edge_count(faces: np.ndarray) -> int:
    """Edges not used by exactly two triangles (0 for a closed 2-manifold)."""
    if len(faces) == 0:
        return 0
    _, count = np.unique(_edge_keys(faces), return_counts=True)
    return int(np.sum(count != 2))


def _collapse_nonmanifold_edges(vertices: np.ndarray, faces: np.ndarray
                                ) -> tuple[np.ndarray, np.ndarray]:
    """Collapse every edge used by more than two triangles to its midpoint."""
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    bad = np.unique(e[_edge_use_count(faces) > 2], axis=0)
    if len(bad) == 0:
        return vertices, faces
    from scipy.sparse.csgraph import connected_components

    n = len(vertices)
    A = sparse.coo_matrix((np.ones(len(bad)), (bad[:, 0], bad[:, 1])), shape=(n, n))
    _, group = connected_components(A, directed=False)
    size = np.bincount(group)
    centre = np.zeros((len(size), 3))
    np.add.at(centre, group, vertices)
    v = vertices.copy()
    merged = size[group] > 1
    v[merged] = centre[group[merged]] / size[group[merged], None]
    # the first vertex of each group represents it
    rep = np.full(len(size), -1, dtype=np.int64)
    rep[group[::-1]] = np.arange(n)[::-1]
    return _compact(v, rep[group][faces])


def _repair_closed(vertices: np.ndarray, faces: np.ndarray, rounds: int = 4
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Remove decimation debris and unzip pinches; collapse what cannot be unzipped."""
    v, f = vertices, faces
    for _ in range(rounds):
        v, f = _compact(v, _remove_glued_tetrahedra(_remove_duplicate_faces(f)))
        v, f = make_manifold(v, f)
        if _open_edge_count(f) == 0:
            break
        v, f = _collapse_nonmanifold_edges(v, f)
    return v, f


def decimate_closed(vertices: np.ndarray, faces: np.ndarray, target_vertices: int, *,
                    min_component_mm3: float = 0.0, attempts: int = 4
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Quadric decimation to about ``target_vertices`` that keeps a closed surface closed.

    ``fast_simplification`` has no link-condition check: it can pinch thin sheets or
    leave tetrahedra and back-to-back triangles behind. Those are removed
    (duplicates, glued tetrahedra), pinched edges and vertices are unzipped
    (:func:`make_manifold`) and pieces under ``min_component_mm3`` dropped; if an edge
    still is not shared by exactly two triangles, decimation is retried with a slightly
    different target (up to ``attempts`` times) and the cleanest result kept.
    """
    import fast_simplification

    best = None
    for attempt in range(attempts):
        target_faces = int(2 * target_vertices) + 17 * attempt
        if target_faces >= len(faces):
            return vertices, faces
        v, f = fast_simplification.simplify(np.asarray(vertices, dtype=np.float64),
                                            np.asarray(faces, dtype=np.int64),
                                            target_count=target_faces)
        v, f = _compact(np.asarray(v, dtype=float), np.asarray(f, dtype=np.int64))
        v, f = _repair_closed(v, f)
        v, f = _drop_small_components(v, f, min_component_mm3)
        bad = _open_edge_count(f)
        if best is None or bad < best[0]:
            best = (bad, v, f)
        if bad == 0:
            break
    return best[1], best[2]


def fuse_surfaces(meshes: Sequence[tuple[np.ndarray, np.ndarray]], voxel_mm: float = 0.75, *,
                  blur_voxels: float = 0.6, smoothing_iterations: int = 5,
                  fill_holes: bool = True, min_component_mm3: float | None = None,
                  target_vertices: int | None = 20_000, noise_mm: float = 0.0,
                  seed: int = 0, timings: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Fuse closed surfaces into one, as thresholding a CT of them would (mm).

    Steps: voxelise the union (:func:`voxelize`, ``voxel_mm``), blur it by a Gaussian
    point-spread function of ``blur_voxels`` voxels (partial volume: bones closer than
    about a voxel merge), extract the 0.5 iso-surface by marching cubes (in mm, with the
    grid origin), drop pieces enclosing less than ``min_component_mm3`` (default 8
    voxels) and, with ``fill_holes``, cavities, Taubin-smooth it
    (``smoothing_iterations``), decimate it to about
    ``target_vertices`` (quadric edge collapse, ``fast_simplification``; ``None`` keeps
    every vertex), and move each vertex along its normal by Gaussian noise of standard
    deviation ``noise_mm``. Returns ``(vertices (M, 3), faces (K, 3))``: closed,
    unlabelled, one connected component per group of touching bones.
    """
    from skimage.measure import marching_cubes

    t = time.perf_counter()
    timings = {} if timings is None else timings
    occ, origin = voxelize(meshes, voxel_mm)
    if fill_holes:
        occ = fill_cavities(occ)
    timings["voxelize_s"] = time.perf_counter() - t
    t = time.perf_counter()
    vol = occ.astype(np.float32)
    if blur_voxels > 0:
        vol = ndimage.gaussian_filter(vol, sigma=blur_voxels, mode="constant", truncate=3.0)
    timings["blur_s"] = time.perf_counter() - t
    t = time.perf_counter()
    if not (vol.max() > 0.5):
        raise TemplateError(
            f"the fused volume is empty at voxel_mm={voxel_mm}: the meshes are thinner than "
            "a voxel or not closed; lower voxel_mm"
        )
    # (a mask restricting marching cubes to a band opens the surface: not used)
    verts, faces, _, _ = marching_cubes(vol, level=0.5, spacing=(voxel_mm,) * 3,
                                        allow_degenerate=False)
    verts = verts + origin
    verts, faces = _compact(verts, faces.astype(np.int64))
    if _signed_volume(verts, faces) < 0:  # make the normals point out of the bone
        faces = faces[:, ::-1].copy()
    min_volume = (2.0 * voxel_mm) ** 3 if min_component_mm3 is None else min_component_mm3
    verts, faces = _drop_small_components(verts, faces, min_volume)
    timings["marching_cubes_s"] = time.perf_counter() - t
    t = time.perf_counter()
    verts = taubin_smooth(verts, faces, smoothing_iterations)
    timings["smooth_s"] = time.perf_counter() - t
    t = time.perf_counter()
    if target_vertices is not None and len(verts) > target_vertices:
        verts, faces = decimate_closed(verts, faces, int(target_vertices),
                                       min_component_mm3=min_volume)
    timings["decimate_s"] = time.perf_counter() - t
    if noise_mm > 0:
        rng = np.random.default_rng(seed)
        n = _vertex_normals(verts, faces)
        verts = verts + rng.normal(scale=noise_mm, size=(len(verts), 1)) * n
    return np.ascontiguousarray(verts, dtype=float), np.ascontiguousarray(faces, dtype=np.int64)


# ---------------------------------------------------------------------------- subject
def _global_motion(rng: np.random.Generator, degrees: float, translation_mm: float,
                   centre: np.ndarray) -> np.ndarray:
    """A rigid transform: rotation by up to ``degrees`` about a random axis through
    ``centre``, then a translation of length ``translation_mm`` in a random direction."""
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    if degrees > 0:
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        R = Rotation.from_rotvec(np.radians(rng.uniform(0, degrees)) * axis).as_matrix()
        T[:3, :3] = R
        T[:3, 3] = centre - R @ centre
    if translation_mm > 0:
        d = rng.normal(size=3)
        T[:3, 3] += translation_mm * d / np.linalg.norm(d)
    return T


def synthetic_subject(
    template: Template,
    *,
    seed: int = 0,
    pose: str | np.ndarray = "within",
    scale_range: tuple[float, float] = (0.85, 1.15),
    smooth_amplitude_mm: float = 1.0,
    bumps_per_bone: int = 3,
    fuse: bool = True,
    voxel_mm: float = 0.75,
    blur_voxels: float = 0.6,
    smoothing_iterations: int = 5,
    target_vertices: int | None = 20_000,
    noise_mm: float = 0.1,
    global_rotation_deg: float = 0.0,
    global_translation_mm: float = 0.0,
) -> SyntheticSubject:
    """A random subject made from ``template``, with its exact ground truth (mm).

    Parameters
    ----------
    template : Template
        The generic skeleton (mm) with joints and limits.
    seed : int
        Every random draw comes from ``numpy.random.default_rng(seed)``: same seed, same
        subject.
    pose : 'within', 'near', 'beyond' or (J, 3) array
        Joint rotation vectors at a random fraction of each joint's limit surface
        (``within`` [0, 1], ``near`` [0.8, 1], ``beyond`` [1, 1.2];
        :func:`random_joint_rotvecs`), or explicit rotation vectors (rad), one row per
        joint of ``template.joints``.
    scale_range : (low, high)
        Scale factor range, drawn independently along each principal axis of the skeleton.
    smooth_amplitude_mm : float
        Amplitude of the smooth shape change of a bone of median size (mm); each bone's
        amplitude is proportional to its size. 0 disables it.
    bumps_per_bone : int
        Gaussian bumps of the smooth field per bone (width 0.4 x bone size).
    fuse : bool
        Fuse the posed bones into one CT-like surface (:func:`fuse_surfaces`); otherwise
        the target is the posed template surface itself (plus noise).
    voxel_mm, blur_voxels, smoothing_iterations, target_vertices
        Passed to :func:`fuse_surfaces`. The default 0.75 mm (a CT-like resolution) makes a
        MyoHand subject in about 2 s on an idle 2-core machine; 0.5 mm (clinical
        high-resolution CT) works and costs about 2.5 times more.
    noise_mm : float
        Standard deviation of the Gaussian noise along the target normals (mm).
    global_rotation_deg, global_translation_mm : float
        Optional rigid motion of the whole subject (a different "scanner frame").
    """
    template.validate()
    rng = np.random.default_rng(seed)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    morphed_rest, morph_info = _morph(template, rng, scale_range, smooth_amplitude_mm,
                                      bumps_per_bone)
    # Shape change only: a joint's two frames move together, so the joints stay at rest.
    morphed = with_positions(template, morphed_rest, joints_together=True)
    masses = template.vertex_masses()
    K = np.stack([kabsch(template.rest[vid], morphed_rest[vid], masses[vid]) for vid in
                  (template.vertex_bone == b for b in range(template.n_bones))])
    timings["morph_s"] = time.perf_counter() - t0

    t = time.perf_counter()
    n_joints = len(template.joints)
    if isinstance(pose, str):
        rotvecs = random_joint_rotvecs(template, rng, pose)
    else:
        rotvecs = np.asarray(pose, dtype=float)
        if rotvecs.shape != (n_joints, 3):
            raise TemplateError(
                f"pose must be a ({n_joints}, 3) array of rotation vectors, one per joint "
                f"(got shape {rotvecs.shape})"
            )
    from ..skeleton import forward_kinematics, posed_positions, posed_template

    transforms = np.asarray(forward_kinematics(morphed, rotvecs), dtype=float)
    G = _global_motion(rng, global_rotation_deg, global_translation_mm,
                       morphed_rest.mean(axis=0))
    if global_rotation_deg > 0 or global_translation_mm > 0:
        transforms = G[None] @ transforms
    truth_positions = np.asarray(posed_positions(morphed, transforms), dtype=float)
    truth = posed_template(morphed, transforms)
    truth.rest = truth_positions.copy()
    truth.current = truth_positions.copy()
    timings["pose_s"] = time.perf_counter() - t

    noise_seed = int(rng.integers(2**31))
    if fuse:
        meshes = [truth.bone_mesh(b) for b in range(truth.n_bones)]
        tv, tf = fuse_surfaces(meshes, voxel_mm, blur_voxels=blur_voxels,
                               smoothing_iterations=smoothing_iterations,
                               target_vertices=target_vertices, noise_mm=noise_mm,
                               seed=noise_seed, timings=timings)
    else:
        tv, tf = truth_positions.copy(), truth.faces.copy()
        if noise_mm > 0:
            n = _vertex_normals(tv, tf)
            tv = tv + np.random.default_rng(noise_seed).normal(
                scale=noise_mm, size=(len(tv), 1)) * n
    timings["total_s"] = time.perf_counter() - t0
    params = {
        "seed": seed, "pose": pose if isinstance(pose, str) else "explicit",
        "scale_range": tuple(scale_range), "smooth_amplitude_mm": smooth_amplitude_mm,
        "bumps_per_bone": bumps_per_bone, "fuse": fuse, "voxel_mm": voxel_mm,
        "blur_voxels": blur_voxels, "smoothing_iterations": smoothing_iterations,
        "target_vertices": target_vertices, "noise_mm": noise_mm,
        "global_transform": G, "morphed_rest": morphed_rest, "timings": timings,
        **morph_info,
    }
    return SyntheticSubject(
        target_vertices=tv, target_faces=tf, truth_positions=truth_positions, truth=truth,
        joint_rotvecs=rotvecs, bone_transforms=transforms, template_transforms=transforms @ K,
        params=params,
    )

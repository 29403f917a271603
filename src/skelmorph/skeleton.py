"""The skeleton graph and its kinematics: spanning forest, rigid groups, forward kinematics.

Bones are nodes and joints edges of the *joint graph*. :func:`spanning_forest` is the one
breadth-first spanning forest every walk of the skeleton uses (forward kinematics, the
articulated fit, the exporters); :func:`rigid_groups` joins the bones held by joints without
an active axis (welds).

Forward kinematics
------------------
Cycles are broken by a breadth-first spanning tree from a root bone; each tree joint is set
to ``J_new = J_rest . {shift, R(r)}`` (``J_rest`` = the joint at the rest frames, the given
rotation and shift applied in the child side of the rest joint), and off-tree joints are
ignored (:func:`spanning_tree` says which).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from typing import NamedTuple

import numpy as np
from numba import njit

from .geometry.rigid import invert
from .geometry.rotations import matrix_to_rotvec, rigid_matrix, rotvec_to_matrix
from .limits import active_axes, as_vectors, joint_arrays
from .model import Template, TemplateError


def check_bone_transforms(template: Template, T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    if T.shape != (template.n_bones, 4, 4):
        raise TemplateError(
            f"bone transforms must have shape ({template.n_bones}, 4, 4), one per bone, "
            f"got {T.shape}"
        )
    return T


@njit(cache=True)
def _pose_points_nb(x, vb, T):
    out = np.empty_like(x)
    for i in range(len(x)):
        b = vb[i]
        for k in range(3):
            out[i, k] = (T[b, k, 0] * x[i, 0] + T[b, k, 1] * x[i, 1] + T[b, k, 2] * x[i, 2]
                         + T[b, k, 3])
    return out



def rigid_groups(template: Template) -> np.ndarray:
    """(B,) int group label of each bone: bones joined by joints without an active axis
    (:func:`active_axes`; welds, MyoHand's carpals) share a label, labels ``0..G-1``."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    B = template.n_bones
    fixed = [(template.bone_index(j.parent), template.bone_index(j.child))
             for j, act in zip(template.joints, active_axes(template), strict=True)
             if not act.any()]
    ij = np.asarray(fixed, dtype=np.int64).reshape(-1, 2)
    graph = coo_matrix((np.ones(len(ij)), (ij[:, 0], ij[:, 1])), shape=(B, B))
    return connected_components(graph, directed=False)[1].astype(np.int64)


def central_root(template: Template) -> int:
    """The heaviest bone of the *central* rigid group (:func:`rigid_groups`): the group
    ``g`` minimising ``sum_b d(g, b)``, ``d`` the number of moving joints between group
    ``g`` and bone ``b`` (each bone counts once, a phalanx as much as a femur). MyoHand's
    palm (carpals and metacarpals), not its forearm: an articulated fit rooted there
    hangs the fewest joints between the root and the bones."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import shortest_path

    label = rigid_groups(template)
    G = int(label.max()) + 1
    mass = template.bone_masses()
    ij = np.asarray([(label[template.bone_index(j.parent)], label[template.bone_index(j.child)])
                     for j in template.joints], dtype=np.int64).reshape(-1, 2)
    graph = coo_matrix((np.ones(len(ij)), (ij[:, 0], ij[:, 1])), shape=(G, G)).tocsr()
    graph.setdiag(0)
    hops = shortest_path(graph, directed=False, unweighted=True)  # (G, G), inf: unjoined
    bones_per_group = np.bincount(label, minlength=G)
    cost = np.where(np.isfinite(hops), hops, G) @ bones_per_group
    centre = int(np.argmin(cost))
    return int(np.argmax(np.where(label == centre, mass, -np.inf)))


def joint_state(template: Template, bone_transforms: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """Shifts (J, 3) (mm) and principal rotation vectors (J, 3) (rad, ``|r| <= pi``).

    Each joint's ``J = pT^-1 cT`` with the frames moved by their bones' transforms,
    ``pT = T_p . pT_rest``; the shift is ``pR^T (ct - pt)`` in the parent frame.
    """
    T = check_bone_transforms(template, bone_transforms)
    if not template.joints:
        return np.zeros((0, 3)), np.zeros((0, 3))
    jp, jc, Fp, Fc, _, _ = joint_arrays(template)
    P = T[jp] @ Fp
    Q = T[jc] @ Fc
    Jm = invert(P) @ Q
    return Jm[:, :3, 3].copy(), matrix_to_rotvec(Jm[:, :3, :3])


def joint_angles(template: Template, bone_transforms: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Rotation vectors (J, 3) rad and shifts (J, 3) mm of posed bones, in FK's convention.

    The inverse of :func:`forward_kinematics`: ``[R(r), t] = J_rest^-1 J`` with
    ``J = pT^-1 cT`` from the frames moved by the bones' transforms and
    ``J_rest = pT_rest^-1 cT_rest``, so ``forward_kinematics(template, r, t)`` gives the
    pose back (up to the root's transform and joints off the spanning tree). Unlike
    :func:`joint_state` (``J`` itself), the rotation is relative to the rest joint.
    """
    T = np.asarray(bone_transforms, dtype=float)
    if not template.joints:
        return np.zeros((0, 3)), np.zeros((0, 3))
    jp, jc, Fp, Fc, _, _ = joint_arrays(template)
    J_rest = invert(Fp) @ Fc
    J = invert(T[jp] @ Fp) @ (T[jc] @ Fc)
    D = invert(J_rest) @ J
    return matrix_to_rotvec(D[:, :3, :3]), D[:, :3, 3].copy()


# ============================================================================ kinematics
def posed_positions(template: Template, bone_transforms: np.ndarray) -> np.ndarray:
    """``template.rest`` moved bone by bone: ``x_i = R_b(i) xr_i + t_b(i)`` (N, 3), mm."""
    T = np.ascontiguousarray(check_bone_transforms(template, bone_transforms))
    return _pose_points_nb(np.ascontiguousarray(template.rest), template.vertex_bone, T)


def posed_template(template: Template, bone_transforms: np.ndarray) -> Template:
    """A copy whose rest (and current) positions are posed and whose frames moved with them.

    Frames follow their bone's transform exactly; non-bone ``surfaces`` are left as they are.
    """
    T = check_bone_transforms(template, bone_transforms)
    out = template.copy()
    out.rest = posed_positions(template, T)
    out.current = out.rest.copy()
    index = {name: b for b, name in enumerate(template.bone_names)}
    for f in out.frames.values():
        f.matrix = T[index[f.bone]] @ f.matrix
    return out


def _default_root(template: Template) -> int:
    children = {j.child for j in template.joints}
    candidates = [b for b, name in enumerate(template.bone_names) if name not in children]
    if not candidates:
        return 0
    mass = template.bone_masses()
    return max(candidates, key=lambda b: mass[b])


class SpanningForest(NamedTuple):
    """The breadth-first spanning forest of the joint graph (:func:`spanning_forest`)."""

    order: list[int]  #: tree joint indices, in the order forward kinematics visits them
    parent_known: list[bool]  #: per ``order`` entry: reached from its parent bone
    root: int  #: the root bone index of the first tree
    off_tree: list[int]  #: joints that close cycles (sorted)
    roots: list[int]  #: the root bone of each tree, ``roots[0] == root``


def spanning_forest(template: Template, root: str | int | None = None) -> SpanningForest:
    """The spanning forest of the joint graph, walked breadth first.

    The tree joints are taken in template order, each unless it closes a cycle (so the
    last joint of a loop, e.g. a patellofemoral or a closing ligament joint, is the one
    left out: ``off_tree``). From ``root`` (a bone name or index; default the heaviest
    bone that is never a joint's child, else bone 0) the tree joints are walked breadth
    first, each bone's joints in template order. Bones not connected to the root get their
    own trees, each rooted at its heaviest bone that is never a joint's child (else its
    heaviest bone). The one forest every walk of the skeleton uses: forward kinematics,
    the articulated fit, the joint search, the MJCF, OpenSim and glTF exporters.
    ``parent_known[k]`` says whether joint ``order[k]`` was reached from its parent bone
    (else from its child: forward kinematics then inverts).
    """
    B = template.n_bones
    if root is None:
        r0 = _default_root(template)
    elif isinstance(root, str):
        r0 = template.bone_index(root)
    else:
        r0 = int(root)
        if not 0 <= r0 < B:
            raise TemplateError(f"root bone index {r0} is outside 0..{B - 1}")
    index = {name: b for b, name in enumerate(template.bone_names)}
    group = list(range(B))  # union-find over bones: the tree joints in template order

    def find(i: int) -> int:
        while group[i] != i:
            group[i] = group[group[i]]
            i = group[i]
        return i

    adj: list[list[tuple[int, int]]] = [[] for _ in range(B)]
    off: list[int] = []
    for j, joint in enumerate(template.joints):
        p, c = index[joint.parent], index[joint.child]
        gp, gc = find(p), find(c)
        if gp == gc:
            off.append(j)
            continue
        group[gp] = gc
        adj[p].append((j, c))
        adj[c].append((j, p))
    visited = np.zeros(B, dtype=bool)
    order: list[int] = []
    parent_known: list[bool] = []
    roots: list[int] = []
    mass = None
    start = r0
    while True:
        roots.append(start)
        visited[start] = True
        queue = deque([start])
        while queue:
            b = queue.popleft()
            for j, other in adj[b]:
                if visited[other]:
                    continue
                visited[other] = True
                order.append(j)
                parent_known.append(index[template.joints[j].parent] == b)
                queue.append(other)
        if visited.all():
            break
        if mass is None:
            mass = template.bone_masses()
            children = np.zeros(B, dtype=bool)
            children[[index[j.child] for j in template.joints]] = True
        rest = np.flatnonzero(~visited)
        free = rest[~children[rest]]
        candidates = free if len(free) else rest
        start = int(candidates[np.argmax(mass[candidates])])
    return SpanningForest(order, parent_known, r0, sorted(off), roots)


def count_cycles(template: Template) -> int:
    """Number of independent cycles of the joint graph (joints off the spanning forest)."""
    return len(spanning_forest(template).off_tree)


def spanning_tree(template: Template, root: str | int | None = None
                  ) -> tuple[list[int], int, list[int]]:
    """Breadth-first spanning tree of the joint graph.

    Returns ``(order, root, off_tree)``: tree joint indices in the order forward kinematics
    visits them, the root bone index (default: the heaviest bone that is never a joint's
    child, else bone 0) and the joints that close cycles (ignored by forward kinematics).
    Bones not connected to the root get their own trees (their joints follow in ``order``).
    :func:`spanning_forest` gives the whole forest (directions, the roots of every tree).
    """
    order, _, r0, off, _ = spanning_forest(template, root)
    return order, r0, off


def _per_joint(template: Template, values, what: str) -> np.ndarray:
    nj = len(template.joints)
    out = np.zeros((nj, 3))
    if values is None:
        return out
    if isinstance(values, Mapping):
        index = {j.name: k for k, j in enumerate(template.joints)}
        for name, v in values.items():
            if name not in index:
                raise TemplateError(
                    f"unknown joint {name!r} in {what}; the template's joints are: "
                    f"{', '.join(index)}"
                )
            out[index[name]] = as_vectors(np.asarray(v, dtype=float).reshape(3), what)
        return out
    arr = as_vectors(np.asarray(values, dtype=float), what)
    if arr.shape != (nj, 3):
        raise TemplateError(f"{what} must have shape ({nj}, 3), one row per joint, got {arr.shape}")
    return arr.copy()


def forward_kinematics(template: Template, rotvecs, shifts=None, *,
                       root: str | int | None = None,
                       root_transform: np.ndarray | None = None) -> np.ndarray:
    """Bone transforms (B, 4, 4), rest -> posed, from joint rotations set relative to rest.

    ``rotvecs``: (J, 3) rad, or a mapping joint name -> (3,) (missing joints stay at rest);
    ``shifts`` likewise in mm (default 0). Each tree joint becomes
    ``J_new = J_rest . [[R(r), t], [0, 1]]`` with ``J_rest = pT_rest^-1 cT_rest``; going
    from the root (transform ``root_transform``, default identity) to the leaves, a child
    gets ``T_c = T_p pT_rest J_new cT_rest^-1`` (a parent reached from its child the inverse
    relation). Off-tree joints (cycles) are ignored; :func:`spanning_tree` lists them.
    With all rotations and shifts 0 every transform is the identity.
    """
    r = _per_joint(template, rotvecs, "rotation vectors")
    t = _per_joint(template, shifts, "shifts")
    order, parent_known, _, _, roots = spanning_forest(template, root)
    T = np.tile(np.eye(4), (template.n_bones, 1, 1))
    if root_transform is not None:
        G = np.asarray(root_transform, dtype=float)
        if G.shape != (4, 4):
            raise TemplateError(f"root_transform must be a 4x4 matrix, got {G.shape}")
        T[roots[0]] = G
    if not template.joints:
        return T
    jp, jc, Fp, Fc, _, _ = joint_arrays(template)
    J_rest = invert(Fp) @ Fc
    J_new = J_rest @ rigid_matrix(rotvec_to_matrix(r), t)
    Fp_inv = invert(Fp)
    Fc_inv = invert(Fc)
    for j, pk in zip(order, parent_known, strict=True):
        if pk:
            T[jc[j]] = T[jp[j]] @ Fp[j] @ J_new[j] @ Fc_inv[j]
        else:
            T[jp[j]] = T[jc[j]] @ Fc[j] @ invert(J_new[j]) @ Fp_inv[j]
    return T



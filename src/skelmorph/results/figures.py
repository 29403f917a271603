"""Pictures of templates, registrations and convergence (matplotlib, headless).

Surfaces are drawn by a small orthographic renderer: vertices are projected on a view
plane, triangles sorted back to front by depth (painter's algorithm) and filled as one
2D ``PolyCollection`` with Lambert shading. Compared with ``mplot3d``'s
``Poly3DCollection`` this is several times faster for 10^4-10^5 triangles, keeps an exact
equal aspect ratio and sorts overlays (template over target) together.

Views are relative to the drawn object's principal axes (so that a person recognises a
hand whatever the model's world frame): ``'front'`` looks along the smallest axis with the
largest one vertical, ``'side'`` along the middle axis, ``'top'`` along the largest one.
A view may also be ``(elevation_deg, azimuth_deg)`` in world axes (z up), as in mplot3d.
Nothing here uses pyplot's global state: figures are ``matplotlib.figure.Figure`` saved
through the Agg canvas.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from ..frames import FRAME_LOCALITY, with_positions
from ..fsutil import atomic_file
from ..model import Template, TemplateError

__all__ = [
    "decimate_for_drawing",
    "plot_convergence",
    "render_error_map",
    "render_registration",
    "render_template",
    "view_basis",
]

MAX_DRAW_FACES = 40_000
_LIGHT = np.array([0.35, 0.45, 0.82])
_LIGHT = _LIGHT / np.linalg.norm(_LIGHT)
_TARGET_RGBA = (0.62, 0.66, 0.72, 0.35)
_TEMPLATE_RGB = (0.93, 0.55, 0.20)


# ------------------------------------------------------------------------------ geometry
#: The world's up is the screen's up only when the model is at least this tall there,
#: as a share of its length (else the long axis is drawn upright).
UPRIGHT_SHARE = 0.3


def view_basis(points: np.ndarray, view: str | tuple[float, float] = "front",
               up: np.ndarray | None = None) -> np.ndarray:
    """A 3x3 matrix whose rows are the screen's right, up and towards-viewer axes.

    Named views use the principal axes ``e1 >= e2 >= e3`` of ``points``: 'front' is
    (right, up, depth) = (e2, e1, e3), 'side' = (e3, e1, -e2), 'top' = (e2, e3, e1).
    Without ``up``, ``e1`` is oriented towards the denser end (a hand's fingers rather than
    its forearm). With the model's world ``up`` (3,) (:func:`skelmorph.model.up_vector`:
    OpenSim y, MuJoCo z), the screen's up is the principal axis closest to it, pointing
    up (a standing leg's pelvis at the top, a dog on its feet), and the other two take
    the places of ``e2, e3`` in size order — unless the model is flat along it (its
    extent there below :data:`UPRIGHT_SHARE` of its length: MyoHand's forearm lies
    horizontal in its world), where the long axis stays up so the picture is not a thin
    strip. The basis is always right-handed. A tuple
    ``(elev, azim)`` gives mplot3d's camera.
    """
    p = np.asarray(points, dtype=float).reshape(-1, 3)
    if isinstance(view, tuple | list) and len(view) == 2:
        el, az = np.radians(view[0]), np.radians(view[1])
        toward = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        up0 = np.array([0.0, 0.0, 1.0])
        right = np.cross(up0, toward)
        if np.linalg.norm(right) < 1e-9:
            right = np.array([0.0, 1.0, 0.0])
        right /= np.linalg.norm(right)
        up = np.cross(toward, right)
        return np.stack([right, up, toward])
    if view not in ("front", "side", "top"):
        raise TemplateError(f"unknown view {view!r}: use 'front', 'side', 'top' or (elev, azim)")
    c = p - p.mean(axis=0)
    _, _, axes = np.linalg.svd(c, full_matrices=False)
    e1, e2, e3 = axes[0], axes[1], axes[2]
    s = c @ e1
    mid = 0.5 * (s.min() + s.max())
    if np.mean(s) < mid:  # more points above the mid-range: that end goes up
        e1 = -e1
    u = None if up is None else np.asarray(up, dtype=float)
    k = None if u is None else int(np.argmax(np.abs(axes @ u)))
    extent = np.ptp(c @ axes.T, axis=0)
    if k is not None and extent[k] >= UPRIGHT_SHARE * extent[0]:
        # the principal axis closest to the world's up goes up (a standing leg, a dog)
        e1 = axes[k] if axes[k] @ u > 0 else -axes[k]
        e2, e3 = (axes[i] for i in range(3) if i != k)
    if np.mean((c @ e2) ** 3) < 0:
        e2 = -e2
    e3 = np.cross(e1, e2)  # right-handed
    if view == "front":
        B = np.stack([e2, e1, -e3])
    elif view == "side":
        B = np.stack([e3, e1, e2])
    else:
        B = np.stack([e2, -e3, e1])
    if np.linalg.det(B) < 0:
        B[0] = -B[0]
    return B


def decimate_for_drawing(vertices: np.ndarray, faces: np.ndarray, face_group: np.ndarray,
                         max_faces: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Fewer triangles for drawing: each group (bone) decimated in proportion.

    Returns ``(vertices, faces, face_group, source_vertex)``, ``source_vertex`` mapping
    each new vertex to its nearest original one (to carry per-vertex values).
    """
    if len(faces) <= max_faces:
        return vertices, faces, face_group, np.arange(len(vertices))
    import fast_simplification
    from scipy.spatial import cKDTree

    keep = max_faces / len(faces)
    out_v, out_f, out_g = [], [], []
    offset = 0
    for g in np.unique(face_group):
        fg = faces[face_group == g]
        used = np.unique(fg)
        remap = np.full(len(vertices), -1, dtype=np.int64)
        remap[used] = np.arange(len(used))
        v, f = vertices[used], remap[fg]
        if len(f) > 40:
            try:
                v, f = fast_simplification.simplify(v, f, target_count=max(20, int(keep * len(f))))
            except Exception:  # noqa: BLE001 - drawing falls back to the full bone
                pass
        out_v.append(np.asarray(v, dtype=float))
        out_f.append(np.asarray(f, dtype=np.int64) + offset)
        out_g.append(np.full(len(f), g))
        offset += len(v)
    V = np.concatenate(out_v)
    src = cKDTree(vertices).query(V)[1]
    return V, np.concatenate(out_f), np.concatenate(out_g), src


def _shade(vertices_view: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Two-sided Lambert intensity per face in [0.3, 1]."""
    tri = vertices_view[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    return 0.3 + 0.7 * np.abs(n @ _LIGHT)


class _Layer:
    """One mesh to draw: vertices, faces and an RGBA colour per face (before shading)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, rgba: np.ndarray,
                 shade: bool = True) -> None:
        self.vertices = np.asarray(vertices, dtype=float)
        self.faces = np.asarray(faces, dtype=np.int64)
        self.rgba = np.asarray(rgba, dtype=float)
        self.shade = shade


def _draw_layers(ax, layers: Sequence[_Layer], basis: np.ndarray,
                 frames: Sequence[np.ndarray] = (), frame_scale: float = 0.0) -> None:
    """Project, depth-sort (all layers together) and draw; axes equal, no ticks."""
    from matplotlib.collections import LineCollection, PolyCollection

    polys, colours, depth = [], [], []
    lo = np.full(2, np.inf)
    hi = np.full(2, -np.inf)
    for layer in layers:
        if len(layer.faces) == 0:
            continue
        pv = layer.vertices @ basis.T  # (n, 3): right, up, towards viewer
        rgba = layer.rgba.copy()
        if layer.shade:
            rgba[:, :3] *= _shade(pv, layer.faces)[:, None]
        polys.append(pv[:, :2][layer.faces])
        colours.append(rgba)
        depth.append(pv[layer.faces, 2].mean(axis=1))
        lo = np.minimum(lo, pv[:, :2].min(axis=0))
        hi = np.maximum(hi, pv[:, :2].max(axis=0))
    if polys:
        P = np.concatenate(polys)
        C = np.clip(np.concatenate(colours), 0, 1)
        order = np.argsort(np.concatenate(depth), kind="stable")  # far first
        edge = C[order].copy()
        coll = PolyCollection(P[order], facecolors=C[order], edgecolors=edge,
                              linewidths=0.15, antialiaseds=False)
        ax.add_collection(coll, autolim=False)  # limits are set below
    if frames and frame_scale > 0:
        segs, cols = [], []
        for T in frames:
            o = basis @ T[:3, 3]
            for k, col in enumerate(((0.9, 0.1, 0.1), (0.1, 0.7, 0.1), (0.1, 0.2, 0.95))):
                e = basis @ (T[:3, 3] + frame_scale * T[:3, k])
                segs.append([o[:2], e[:2]])
                cols.append(col)
        ax.add_collection(LineCollection(segs, colors=cols, linewidths=1.2, zorder=5),
                          autolim=False)
    if np.all(np.isfinite(lo)):
        pad = 0.04 * float(np.max(hi - lo))
        ax.set_xlim(lo[0] - pad, hi[0] + pad)
        ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    for side in ax.spines.values():
        side.set_visible(False)


def _bone_palette(n: int) -> np.ndarray:
    """Distinct RGBA colours for ``n`` bones (tab20, tab20b, tab20c cycled)."""
    from matplotlib import colormaps

    base = np.concatenate([colormaps[name](np.linspace(0, 1, 20)) for name in
                           ("tab20", "tab20b", "tab20c")])
    return base[np.arange(n) % len(base)]


def _save(fig, path: str | Path) -> Path:
    from matplotlib import rcParams
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    out = Path(path)
    if not out.suffix:  # as matplotlib names it: the default format's suffix is added
        out = out.with_name(f"{out.name}.{rcParams['savefig.format']}")
    FigureCanvasAgg(fig)
    with atomic_file(out) as staged:
        fig.savefig(staged, dpi=fig.dpi)
    return out


def _figure(n_panels: int, panel_inches: float = 4.2, extra_width: float = 0.0, dpi: int = 110,
            aspect: float = 1.0):
    """A figure for ``n_panels`` pictures of width/height ``aspect`` each (clamped)."""
    from matplotlib.figure import Figure

    height = 6.0 if aspect < 1.0 else panel_inches
    width = float(np.clip(aspect, 0.35, 2.5)) * height
    fig = Figure(figsize=(width * n_panels + extra_width + 0.4, height + 0.6), dpi=dpi)
    return fig


def _aspect(points: np.ndarray, views, up: np.ndarray | None = None) -> float:
    """Mean width/height of the projected bounding boxes of ``points`` in ``views``."""
    r = []
    for view in views:
        p = np.asarray(points, dtype=float) @ view_basis(points, view, up)[:2].T
        ext = np.ptp(p, axis=0)
        r.append(ext[0] / max(ext[1], 1e-9))
    return float(np.mean(r))


def _check_positions(positions: np.ndarray | None, n: int, what: str) -> np.ndarray | None:
    if positions is None:
        return None
    p = np.asarray(positions, dtype=float)
    if p.shape != (n, 3):
        raise TemplateError(f"{what} must have shape ({n}, 3), one row per vertex (got {p.shape})")
    return p


def _vertex_colours(values: np.ndarray, vmax: float | None, cmap: str = "viridis"):
    from matplotlib import colormaps
    from matplotlib.colors import Normalize

    vals = np.asarray(values, dtype=float)
    top = float(np.nanpercentile(vals, 99)) if vmax is None else float(vmax)
    norm = Normalize(vmin=0.0, vmax=max(top, 1e-9))
    return colormaps[cmap](norm(vals)), norm, colormaps[cmap]


# ------------------------------------------------------------------------------ pictures
def render_template(template: Template, path: str | Path, *, positions: np.ndarray | None = None,
                    frames: bool = True, frame_scale_mm: float | None = None,
                    colors: str | np.ndarray = "bone", title: str | None = None,
                    views: Sequence[str | tuple[float, float]] = ("front", "side"),
                    max_faces: int = MAX_DRAW_FACES,
                    locality: float = FRAME_LOCALITY) -> Path:
    """Draw a skeleton as shaded triangles coloured per bone, with its frames (PNG).

    Parameters
    ----------
    template : Template
    path : str or Path
        Output picture (PNG by its suffix; any format matplotlib writes).
    positions : (N, 3), optional
        Vertex positions to draw instead of ``template.rest`` (mm); frames then follow their
        bones (:func:`skelmorph.frames.with_positions` with ``locality``, the registration's
        ``schedule.frame_locality``).
    frames : bool
        Draw every frame as RGB = xyz axes of length ``frame_scale_mm`` (default 0.4 x the
        median bone size).
    colors : 'bone', a matplotlib colour, or (N,) values
        Per-bone palette, one colour, or a per-vertex scalar drawn with a colour bar.
    views : sequence of views
        One panel each (see :func:`view_basis`), upright in the model's world
        (:func:`skelmorph.model.up_vector`) when its source format says which way is up.
    max_faces : int
        Bones are decimated (in proportion) for drawing above this many triangles.
    """
    from matplotlib.colors import to_rgba

    from ..model import up_vector

    pos = _check_positions(positions, template.n_vertices, "positions")
    shown = template if pos is None else with_positions(template, pos, locality=locality)
    V = shown.rest
    face_bone = template.vertex_bone[template.faces[:, 0]]
    values = None
    if isinstance(colors, np.ndarray) or (not isinstance(colors, str) and np.ndim(colors) == 1
                                          and len(colors) == template.n_vertices):
        values = np.asarray(colors, dtype=float)
        if values.shape != (template.n_vertices,):
            raise TemplateError(
                f"colors as values must have one entry per vertex ({template.n_vertices})"
            )
    Vd, Fd, Gd, src = decimate_for_drawing(V, template.faces, face_bone, max_faces)
    norm = cmap = None
    if values is not None:
        vc, norm, cmap = _vertex_colours(values[src], None)
        rgba = vc[Fd].mean(axis=1)
    elif colors == "bone":
        rgba = _bone_palette(template.n_bones)[Gd]
    else:
        rgba = np.tile(np.array(to_rgba(colors)), (len(Fd), 1))
    sizes = [np.ptp(V[template.vertex_bone == b], axis=0).max() for b in range(template.n_bones)
             if np.any(template.vertex_bone == b)]
    scale = 0.4 * float(np.median(sizes)) if frame_scale_mm is None else float(frame_scale_mm)
    mats = [f.matrix for f in shown.frames.values()] if frames else []
    fig = _figure(len(views), extra_width=1.0 if values is not None else 0.0,
                  aspect=_aspect(V, views, up_vector(template)))
    for k, view in enumerate(views):
        ax = fig.add_subplot(1, len(views), k + 1)
        _draw_layers(ax, [_Layer(Vd, Fd, rgba)], view_basis(V, view, up_vector(template)),
                     mats, scale)
        ax.set_title(view if isinstance(view, str) else f"elev {view[0]}, azim {view[1]}",
                     fontsize=9)
    if values is not None:
        from matplotlib.cm import ScalarMappable

        fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=fig.axes, shrink=0.7)
    name = template.metadata.get("name", "template")
    fig.suptitle(title or f"{name}: {template.n_bones} bones, {template.n_vertices} vertices, "
                 f"{len(template.joints)} joints", fontsize=10)
    return _save(fig, path)


def render_registration(template_positions_before: np.ndarray, positions_after: np.ndarray,
                        faces: np.ndarray, target_vertices: np.ndarray, target_faces: np.ndarray,
                        vertex_error_mm: np.ndarray, path: str | Path, *,
                        title: str | None = None, view: str | tuple[float, float] = "front",
                        vmax_mm: float | None = None, max_faces: int = MAX_DRAW_FACES,
                        up: np.ndarray | None = None) -> Path:
    """Before / after / error panels of a registration (PNG).

    Panels: the template before (orange) over the target (translucent grey); the same
    after; the registered template coloured by ``vertex_error_mm`` (N,) with a colour bar
    in mm (default range 0 to the 99th percentile, or ``vmax_mm``). All panels share one
    view, computed from the target, upright along ``up`` (the world's up, (3,)) if given.
    """
    before = np.asarray(template_positions_before, dtype=float)
    after = _check_positions(positions_after, len(before), "positions_after")
    err = np.asarray(vertex_error_mm, dtype=float).ravel()
    if len(err) != len(before):
        raise TemplateError(
            f"vertex_error_mm must have one value per template vertex ({len(before)}), "
            f"got {len(err)}"
        )
    F = np.asarray(faces, dtype=np.int64)
    TV = np.asarray(target_vertices, dtype=float)
    TF = np.asarray(target_faces, dtype=np.int64)
    group = np.zeros(len(F), dtype=np.int64)
    Vb, Fb, _, _ = decimate_for_drawing(before, F, group, max_faces // 2)
    Va, Fa, _, src = decimate_for_drawing(after, F, group, max_faces // 2)
    # the target is drawn translucent under the template: a quarter of the budget shows it
    Vt, Ft, _, _ = decimate_for_drawing(TV, TF, np.zeros(len(TF), dtype=np.int64),
                                         max_faces // 4)
    basis = view_basis(TV, view, up)
    tgt = np.tile(np.array(_TARGET_RGBA), (len(Ft), 1))
    fig = _figure(3, extra_width=0.8, aspect=_aspect(TV, [view], up))
    panels = [("before", Vb, Fb), ("after", Va, Fa)]
    for k, (label, Vx, Fx) in enumerate(panels):
        ax = fig.add_subplot(1, 3, k + 1)
        tpl = np.tile(np.array((*_TEMPLATE_RGB, 1.0)), (len(Fx), 1))
        _draw_layers(ax, [_Layer(Vt, Ft, tgt), _Layer(Vx, Fx, tpl)], basis)
        ax.set_title(label, fontsize=9)
    ax = fig.add_subplot(1, 3, 3)
    vc, norm, cmap = _vertex_colours(err[src], vmax_mm, cmap="magma")
    _draw_layers(ax, [_Layer(Va, Fa, vc[Fa].mean(axis=1))], basis)
    ax.set_title(f"error: mean {err.mean():.2f} mm, p95 {np.percentile(err, 95):.2f} mm",
                 fontsize=9)
    from matplotlib.cm import ScalarMappable

    fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=ax, shrink=0.7, label="mm")
    head = f"{title}\n" if title else ""
    fig.suptitle(f"{head}template (orange) over target (grey)", fontsize=10)
    return _save(fig, path)


def render_error_map(positions: np.ndarray, faces: np.ndarray, vertex_error_mm: np.ndarray,
                     path: str | Path, *, vertex_bone: np.ndarray | None = None,
                     bone_names: Sequence[str] | None = None, title: str | None = None,
                     views: Sequence[str | tuple[float, float]] = ("front", "side"),
                     vmax_mm: float | None = None, max_faces: int = MAX_DRAW_FACES) -> Path:
    """Per-vertex error drawn on the surface, plus per-bone mean and p95 bars (PNG).

    ``vertex_error_mm`` (N,) in mm; with ``vertex_bone`` and ``bone_names`` a bar chart
    of each bone's mean and 95th percentile is added.
    """
    P = np.asarray(positions, dtype=float)
    F = np.asarray(faces, dtype=np.int64)
    err = np.asarray(vertex_error_mm, dtype=float).ravel()
    if len(err) != len(P):
        raise TemplateError(f"vertex_error_mm must have one value per vertex ({len(P)})")
    group = (np.zeros(len(F), dtype=np.int64) if vertex_bone is None
             else np.asarray(vertex_bone, dtype=np.int64)[F[:, 0]])
    Vd, Fd, _, src = decimate_for_drawing(P, F, group, max_faces)
    vc, norm, cmap = _vertex_colours(err[src], vmax_mm, cmap="magma")
    bars = vertex_bone is not None and bone_names is not None
    n = len(views) + (1 if bars else 0)
    fig = _figure(n, extra_width=1.0 + (2.0 if bars else 0.0), aspect=_aspect(P, views))
    axes = []
    for k, view in enumerate(views):
        ax = fig.add_subplot(1, n, k + 1)
        _draw_layers(ax, [_Layer(Vd, Fd, vc[Fd].mean(axis=1))], view_basis(P, view))
        ax.set_title(view if isinstance(view, str) else str(view), fontsize=9)
        axes.append(ax)
    from matplotlib.cm import ScalarMappable

    fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=axes, shrink=0.6, label="mm",
                 orientation="horizontal", pad=0.03, fraction=0.05)
    if bars:
        vb = np.asarray(vertex_bone, dtype=np.int64)
        rows = [{"bone": name, "mean": float(err[vb == b].mean()),
                 "p95": float(np.percentile(err[vb == b], 95))}
                for b, name in enumerate(bone_names) if np.any(vb == b)]
        ax = fig.add_subplot(1, n, n)
        y = np.arange(len(rows))
        ax.barh(y, [r["p95"] for r in rows], color="0.75", label="p95")
        ax.barh(y, [r["mean"] for r in rows], color="C3", label="mean")
        ax.set_yticks(y, [r["bone"] for r in rows], fontsize=6)
        ax.invert_yaxis()
        ax.set_xlabel("error (mm)")
        ax.legend(fontsize=7)
    fig.suptitle(title or f"error: mean {err.mean():.2f} mm, p95 {np.percentile(err, 95):.2f} mm",
                 fontsize=10)
    return _save(fig, path)


def _time_keys(history: Sequence[Mapping]) -> list[str]:
    keys: list[str] = []
    for h in history:
        for k, v in h.items():
            if k in keys or not isinstance(v, int | float | np.floating | np.integer):
                continue
            if k.endswith("_ms") or k.endswith("_s") or "time" in k:
                keys.append(k)
    return keys


def plot_convergence(history: Sequence[Mapping], path: str | Path, *,
                     title: str | None = None) -> Path:
    """Mean displacement, residual and per-step times along the iterations (PNG).

    ``history``: one dict per iteration with any of ``iteration``, ``level``,
    ``mean_displacement`` (mm), ``residual`` (mm) and step timings (keys ending in
    ``_ms`` or ``_s``, or containing ``time``). Level changes are drawn as dashed lines.
    """
    if not history:
        raise TemplateError("plot_convergence: the history is empty (no iteration ran)")
    it = np.array([h.get("iteration", k) for k, h in enumerate(history)], dtype=float)
    x = np.arange(len(history)) if len(np.unique(it)) < len(it) else it
    fig = _figure(3, panel_inches=3.6)
    fig.set_size_inches(11, 3.6)
    series = [("mean_displacement", "mean displacement (mm)"), ("residual", "residual (mm)")]
    levels = [h.get("level") for h in history]
    changes = [x[k] for k in range(1, len(levels)) if levels[k] != levels[k - 1]]
    for k, (key, label) in enumerate(series):
        ax = fig.add_subplot(1, 3, k + 1)
        y = np.array([h.get(key, np.nan) for h in history], dtype=float)
        if np.any(np.isfinite(y)):
            ax.plot(x, y, ".-", lw=1, ms=3)
            if np.nanmin(y) > 0 and np.nanmax(y) / np.nanmin(y) > 20:
                ax.set_yscale("log")
        else:
            ax.text(0.5, 0.5, f"no '{key}'", ha="center", va="center", transform=ax.transAxes)
        for c in changes:
            ax.axvline(c, color="0.6", ls="--", lw=0.8)
        ax.set_xlabel("iteration")
        ax.set_title(label, fontsize=9)
    ax = fig.add_subplot(1, 3, 3)
    keys = _time_keys(history)
    for key in keys:
        scale = 1000.0 if key.endswith("_s") else 1.0
        y = np.array([h.get(key, np.nan) for h in history], dtype=float) * scale
        label = key[:-2] + "_ms" if key.endswith("_s") else key
        sparse = np.isfinite(y).sum() < 0.2 * len(y)  # once per level (pose, search)
        ax.plot(x, y, "o" if sparse else "-", lw=1, ms=4, label=label)
    if keys:
        ax.legend(fontsize=6)
        ax.set_ylabel("ms")
    else:
        ax.text(0.5, 0.5, "no step timings", ha="center", va="center", transform=ax.transAxes)
    for c in changes:
        ax.axvline(c, color="0.6", ls="--", lw=0.8)
    ax.set_xlabel("iteration")
    ax.set_title("step times per iteration", fontsize=9)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.subplots_adjust(left=0.05, right=0.99, bottom=0.13, top=0.85 if title else 0.91,
                        wspace=0.22)  # fixed: tight_layout measured every text (0.15 s)
    return _save(fig, path)

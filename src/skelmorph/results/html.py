"""One self-contained HTML page about a registration result folder (no network needed).

:func:`write_report` reads a folder written by :func:`skelmorph.results.folder.write_registration`
(``model/``, ``metrics.json``, ``history.json``, ``before_after.png``,
``convergence.png``) and, when present, ``source/`` (the input template, native format)
and ``target.ply`` (or ``target.stl``/``.obj``/``.off``: the target surface, mm). It writes
one HTML file with everything inline:

* an interactive 3D view (drag to turn, wheel to zoom, checkboxes for the layers): the
  result coloured by its per-vertex distance to the target (mm; colour bar), the target
  (translucent grey) and the source template (orange), and the joint frames of the result
  (x red, y green, z blue). The renderer is a small 2D-canvas painter's-algorithm drawer
  written here (flat Lambert shading, triangles sorted by depth): it needs no WebGL, so
  it draws in any browser, headless ones included. Meshes are decimated for display
  (``max_faces`` triangles per layer,
  :func:`skelmorph.results.figures.decimate_for_drawing`) and stored as base64
  float32/uint32 arrays;
* the convergence plot as inline SVG (residual and mean displacement per iteration, log
  scale, levels marked) and the PNG pictures of the folder (base64);
* tables: summary numbers, per-bone distances, per-joint rotation of the result
  (``J = pT^-1 cT`` in degrees, its limit value ``f(r)``, valid or not) and limits.

Without a target the colours are each bone's mean distance from ``metrics.json``.
When the page has drawn, the script sets ``data-drawn`` on ``<body>`` to the number of
non-background pixels it sampled (and ``data-error`` if a script error happened): a
headless browser test reads them.
"""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path

import numpy as np

from ..fsutil import write_text_atomic
from ..model import Template, TemplateError

__all__ = ["report_data", "write_report"]

TARGET_NAMES = ("target.ply", "target.stl", "target.obj", "target.off", "target.vtp")


def _b64(array: np.ndarray, dtype: str) -> str:
    return base64.b64encode(np.ascontiguousarray(array, dtype=dtype).tobytes()).decode("ascii")


def _png(path: Path) -> str | None:
    if not path.is_file():
        return None
    return "data:image/png;base64," + base64.b64encode(path.read_bytes()).decode("ascii")


def _mesh_layer(name: str, v: np.ndarray, f: np.ndarray, values: np.ndarray | None,
                colour: tuple[float, float, float], alpha: float, max_faces: int,
                visible: bool = True) -> dict:
    from .figures import decimate_for_drawing

    V, Fd, _, src = decimate_for_drawing(np.asarray(v, float), np.asarray(f, np.int64),
                                          np.zeros(len(f), dtype=np.int64), max_faces)
    layer = {"name": name, "positions": _b64(V, "<f4"), "faces": _b64(Fd, "<u4"),
             "n_vertices": int(len(V)), "n_faces": int(len(Fd)),
             "colour": list(colour), "alpha": alpha, "visible": visible}
    if values is not None:
        layer["values"] = _b64(np.asarray(values, float)[src], "<f4")
    return layer


def _load_result_target(result_dir: Path):
    from ..formats.meshes import load_mesh

    for name in TARGET_NAMES:
        p = result_dir / name
        if p.is_file():
            return load_mesh(p, clean=False, check_units=False)
    return None


def _joint_rows(t: Template) -> list[dict]:
    from ..limits import representative_rotvecs
    from ..skeleton import joint_state

    if not t.joints:
        return []
    shifts, rot = joint_state(t, np.tile(np.eye(4), (t.n_bones, 1, 1)))
    ang = np.stack([j.limits.angles for j in t.joints])
    rot, values = representative_rotvecs(rot, ang)
    rows = []
    for k, j in enumerate(t.joints):
        rows.append({
            "joint": j.name, "parent": j.parent, "child": j.child,
            "dofs": ", ".join(d for d in j.dofs if d) or "-",
            "rotation_deg": np.degrees(rot[k]).round(2).tolist(),
            "shift_mm": float(np.linalg.norm(shifts[k])),
            "limit_value": float(values[k]),
            "valid": bool(values[k] <= 1 + 1e-6 and
                          np.linalg.norm(shifts[k]) <= j.limits.shift + 1e-6),
            "limits_deg": np.degrees(j.limits.angles).round(1).tolist(),
            "shift_limit_mm": j.limits.shift,
        })
    return rows


def report_data(result_dir, *, max_faces: int = 30_000) -> dict:
    """Everything the page shows, as a JSON-serialisable dict (module doc)."""
    from ..formats.native import is_native, load_native
    from ..geometry.closest import TriangleBVH
    from ..registration import bone_scale

    d = Path(result_dir)
    if not (d / "model").exists():
        raise TemplateError(f"{d} is not a registration result folder (no model/): give the "
                            "folder written by `skelmorph register -o`")
    model = load_native(d / "model")
    metrics = (json.loads((d / "metrics.json").read_text(encoding="utf-8"))
               if (d / "metrics.json").is_file() else {})
    history = (json.loads((d / "history.json").read_text(encoding="utf-8"))
               if (d / "history.json").is_file() else [])
    target = _load_result_target(d)
    if target is not None:
        err = TriangleBVH(np.asarray(target[0], float), np.asarray(target[1], np.int64)).query(
            model.rest).distance
        err_kind = "distance to the target (mm)"
    else:
        per_bone = {b["bone"]: b["mean_mm"] for b in metrics.get("bones", [])}
        err = np.array([per_bone.get(n, 0.0) for n in model.bone_names])[model.vertex_bone]
        err_kind = "bone's mean distance to the target (mm, metrics.json)"
    layers = [_mesh_layer("result", model.rest, model.faces, err, (0.9, 0.9, 0.85), 1.0,
                          max_faces)]
    if target is not None:
        layers.append(_mesh_layer("target", target[0], target[1], None, (0.6, 0.6, 0.65),
                                  0.35, max_faces))
    source = None
    if is_native(d / "source"):
        source = load_native(d / "source")
        layers.append(_mesh_layer("template", source.rest, source.faces, None,
                                  (0.95, 0.55, 0.15), 0.5, max_faces,
                                  visible=False))
    scale = bone_scale(model)
    frames = []
    for j in model.joints:
        F = model.frames[j.child_frame].matrix
        frames.append({"name": j.name, "origin": F[:3, 3].tolist(),
                       "axes": F[:3, :3].T.tolist()})
    vmax = float(np.percentile(err, 99)) if len(err) else 1.0
    return {
        "title": f"skelmorph registration: {d.name}",
        "layers": layers, "frames": frames, "axis_length": 0.25 * scale,
        "error": {"kind": err_kind, "vmax": max(vmax, 1e-6), "mean": float(err.mean()),
                  "p95": float(np.percentile(err, 95))},
        "metrics": metrics, "history": history, "joints": _joint_rows(model),
        "bones": metrics.get("bones", []),
        "images": {k: v for k, v in (("before_after", _png(d / "before_after.png")),
                                     ("convergence", _png(d / "convergence.png"))) if v},
        "model": {"bones": model.n_bones, "vertices": model.n_vertices,
                  "joints": len(model.joints), "frames": len(model.frames)},
        "has_target": target is not None, "has_source": source is not None,
    }


# ---------------------------------------------------------------------- page parts
def _svg_convergence(history: list[dict], width: int = 640, height: int = 260) -> str:
    if not history:
        return "<p>No history.json in the folder.</p>"
    res = np.array([max(float(r.get("residual", np.nan)), 1e-9) for r in history])
    disp = np.array([max(float(r.get("mean_displacement", np.nan)), 1e-9) for r in history])
    n = len(history)
    allv = np.concatenate([res[np.isfinite(res)], disp[np.isfinite(disp)]])
    lo, hi = np.log10(allv.min()), np.log10(allv.max())
    if hi - lo < 1e-9:
        lo, hi = lo - 1, hi + 1
    L, R, T, Bm = 56, 12, 14, 34

    def xy(i: int, v: float) -> tuple[float, float]:
        x = L + (width - L - R) * (i / max(n - 1, 1))
        y = T + (height - T - Bm) * (1 - (np.log10(v) - lo) / (hi - lo))
        return x, y

    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
             f'viewBox="0 0 {width} {height}" role="img" aria-label="convergence">',
             f'<rect x="{L}" y="{T}" width="{width - L - R}" height="{height - T - Bm}" '
             'fill="#fafafa" stroke="#999"/>']
    for e in range(int(np.floor(lo)), int(np.ceil(hi)) + 1):
        if lo <= e <= hi:
            _, y = xy(0, 10.0**e)
            parts.append(f'<line x1="{L}" x2="{width - R}" y1="{y:.1f}" y2="{y:.1f}" '
                         'stroke="#ddd"/>')
            parts.append(f'<text x="{L - 6}" y="{y + 4:.1f}" font-size="11" '
                         f'text-anchor="end">1e{e}</text>')
    last = None
    for i, r in enumerate(history):
        if r.get("level") != last:
            x, _ = xy(i, 10**lo)
            parts.append(f'<line x1="{x:.1f}" x2="{x:.1f}" y1="{T}" y2="{height - Bm}" '
                         'stroke="#bbb" stroke-dasharray="3,3"/>')
            parts.append(f'<text x="{x + 3:.1f}" y="{T + 11}" font-size="10" fill="#666">'
                         f'{html.escape(str(r.get("kind", r.get("level"))))}</text>')
            last = r.get("level")
    for values, colour in ((res, "#c0392b"), (disp, "#2471a3")):
        pts = " ".join(f"{x:.1f},{y:.1f}" for x, y in (xy(i, v) for i, v in enumerate(values)
                                                        if np.isfinite(v)))
        parts.append(f'<polyline fill="none" stroke="{colour}" stroke-width="1.6" '
                     f'points="{pts}"/>')
    parts.append(f'<text x="{L}" y="{height - 8}" font-size="11" fill="#c0392b">'
                 'residual (mm)</text>')
    parts.append(f'<text x="{L + 110}" y="{height - 8}" font-size="11" fill="#2471a3">'
                 'mean displacement per iteration (mm)</text>')
    parts.append(f'<text x="{width - R}" y="{height - 8}" font-size="11" text-anchor="end">'
                 f'iteration (total {n})</text>')
    parts.append("</svg>")
    return "".join(parts)


def _table(rows: list[list], header: list[str], cls: str = "") -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>"
                   for r in rows)
    return f'<table class="{cls}"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'


def _fmt(v, nd: int = 3) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)):
        return str(v)
    try:
        return f"{float(v):.{nd}f}"
    except (TypeError, ValueError):
        return str(v)


_CSS = """
body{font:14px/1.4 system-ui,sans-serif;margin:18px;color:#222;max-width:1200px}
h1{font-size:20px}h2{font-size:16px;margin-top:26px;border-bottom:1px solid #ddd}
table{border-collapse:collapse;font-size:12px;margin:6px 0}
td,th{border:1px solid #ddd;padding:2px 6px;text-align:right}
th{background:#f3f3f3}td:first-child,th:first-child{text-align:left}
tr.bad td{background:#fde2e2}
#view{border:1px solid #bbb;background:#ffffff;cursor:grab;touch-action:none}
.controls label{margin-right:12px}.bar{display:flex;align-items:center;gap:6px}
img{max-width:100%;border:1px solid #ddd}.scroll{max-height:420px;overflow:auto}
"""

_JS = r"""
(function(){
'use strict';
const DATA = JSON.parse(document.getElementById('skelmorph-data').textContent);
window.addEventListener('error', e => { document.body.dataset.error = String(e.message); });
function dec(b64, T){ const s = atob(b64); const u = new Uint8Array(s.length);
  for (let i = 0; i < s.length; i++) u[i] = s.charCodeAt(i); return new T(u.buffer); }
function viridis(t){ t = Math.min(1, Math.max(0, t));
  const c = [[68,1,84],[59,82,139],[33,145,140],[94,201,98],[253,231,37]];
  const x = t * 4, i = Math.min(3, Math.floor(x)), f = x - i;
  return [0,1,2].map(k => c[i][k] + f * (c[i+1][k] - c[i][k])); }
const layers = DATA.layers.map(L => ({name: L.name, P: dec(L.positions, Float32Array),
  F: dec(L.faces, Uint32Array), V: L.values ? dec(L.values, Float32Array) : null,
  colour: L.colour, alpha: L.alpha, visible: L.visible}));
const canvas = document.getElementById('view'), ctx = canvas.getContext('2d');
// centre and size from all layers
// centre on the layers shown at first (the result and the target)
let lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
for (const L of layers) { if (!L.visible) continue;
  for (let i = 0; i < L.P.length; i += 3) for (let k = 0; k < 3; k++) {
    lo[k] = Math.min(lo[k], L.P[i+k]); hi[k] = Math.max(hi[k], L.P[i+k]); } }
const centre = [0,1,2].map(k => 0.5 * (lo[k] + hi[k]));
let yaw = 0.6, pitch = -0.35, zoom = 1.0, showFrames = true, fit = 0;
function autofit(R){ // pixels per mm so that the shown layers fill 90% of the canvas
  let ex = 1e-9, ey = 1e-9;
  for (const L of layers) { if (!L.visible) continue;
    for (let i = 0; i < L.P.length; i += 3) {
      const p = [L.P[i]-centre[0], L.P[i+1]-centre[1], L.P[i+2]-centre[2]];
      ex = Math.max(ex, Math.abs(R[0][0]*p[0] + R[0][1]*p[1] + R[0][2]*p[2]));
      ey = Math.max(ey, Math.abs(R[1][0]*p[0] + R[1][1]*p[1] + R[1][2]*p[2])); } }
  return 0.45 * Math.min(canvas.width / ex, canvas.height / ey); }
function rot(){ const cy = Math.cos(yaw), sy = Math.sin(yaw);
  const cp = Math.cos(pitch), sp = Math.sin(pitch);
  // rows of the view rotation: turn about world z (up), then tilt about screen x
  return [[cy, -sy, 0], [sy*sp, cy*sp, cp], [sy*cp, cy*cp, -sp]]; }
function draw(){
  const W = canvas.width, H = canvas.height, R = rot();
  if (!fit) fit = autofit(R);
  const s = zoom * fit;
  ctx.fillStyle = '#ffffff'; ctx.fillRect(0, 0, W, H);
  const tris = [];
  const light = [0.3, -0.5, 0.8], ln = Math.hypot(...light);
  for (const L of layers) { if (!L.visible) continue;
    const n = L.P.length / 3, X = new Float32Array(n*3);
    for (let i = 0; i < n; i++) {
      const p = [L.P[3*i]-centre[0], L.P[3*i+1]-centre[1], L.P[3*i+2]-centre[2]];
      for (let k = 0; k < 3; k++) X[3*i+k] = R[k][0]*p[0] + R[k][1]*p[1] + R[k][2]*p[2]; }
    for (let f = 0; f < L.F.length; f += 3) { const a = L.F[f], b = L.F[f+1], c = L.F[f+2];
      const ux = X[3*b]-X[3*a], uy = X[3*b+1]-X[3*a+1], uz = X[3*b+2]-X[3*a+2];
      const vx = X[3*c]-X[3*a], vy = X[3*c+1]-X[3*a+1], vz = X[3*c+2]-X[3*a+2];
      const nx = uy*vz-uz*vy, ny = uz*vx-ux*vz, nz = ux*vy-uy*vx, nn = Math.hypot(nx, ny, nz) || 1;
      const shade = 0.35 + 0.65 * Math.abs((nx*light[0] + ny*light[1] + nz*light[2]) / (nn*ln));
      let col = L.colour.map(x => 255*x);
      if (L.V) col = viridis((L.V[a] + L.V[b] + L.V[c]) / (3 * DATA.error.vmax));
      tris.push([(X[3*a+2]+X[3*b+2]+X[3*c+2])/3, X[3*a],X[3*a+1],X[3*b],X[3*b+1],X[3*c],X[3*c+1],
                 col.map(x => Math.round(x*shade)), L.alpha]); } }
  tris.sort((p, q) => p[0] - q[0]);
  for (const t of tris) { ctx.beginPath();
    ctx.moveTo(W/2 + s*t[1], H/2 - s*t[2]); ctx.lineTo(W/2 + s*t[3], H/2 - s*t[4]);
    ctx.lineTo(W/2 + s*t[5], H/2 - s*t[6]); ctx.closePath();
    ctx.fillStyle = `rgba(${t[7][0]},${t[7][1]},${t[7][2]},${t[8]})`; ctx.fill();
    if (t[8] >= 1) { ctx.strokeStyle = ctx.fillStyle; ctx.lineWidth = 0.5; ctx.stroke(); } }
  if (showFrames) { const cols = ['#d62728', '#2ca02c', '#1f77b4'];
    for (const fr of DATA.frames) { const o = fr.origin.map((x, k) => x - centre[k]);
      const po = [0,1].map(k => R[k][0]*o[0] + R[k][1]*o[1] + R[k][2]*o[2]);
      for (let a = 0; a < 3; a++) {
        const e = fr.axes[a].map((x, k) => o[k] + DATA.axis_length * x);
        const pe = [0,1].map(k => R[k][0]*e[0] + R[k][1]*e[1] + R[k][2]*e[2]);
        ctx.beginPath(); ctx.moveTo(W/2 + s*po[0], H/2 - s*po[1]);
        ctx.lineTo(W/2 + s*pe[0], H/2 - s*pe[1]);
        ctx.strokeStyle = cols[a]; ctx.lineWidth = 1.5; ctx.stroke(); } } }
  // sampled count of non-background pixels, for tests
  const img = ctx.getImageData(0, 0, W, H).data; let drawn = 0;
  for (let i = 0; i < img.length; i += 4 * 7)
    if (img[i] < 250 || img[i+1] < 250 || img[i+2] < 250) drawn++;
  document.body.dataset.drawn = String(drawn);
}
let drag = null;
canvas.addEventListener('pointerdown', e => {
  drag = [e.clientX, e.clientY]; canvas.setPointerCapture(e.pointerId); });
canvas.addEventListener('pointermove', e => { if (!drag) return; yaw += 0.01*(e.clientX-drag[0]);
  pitch = Math.max(-1.57, Math.min(1.57, pitch + 0.01*(e.clientY-drag[1])));
  drag = [e.clientX, e.clientY]; draw(); });
canvas.addEventListener('pointerup', () => { drag = null; });
canvas.addEventListener('wheel', e => {
  e.preventDefault(); zoom *= Math.exp(-0.001*e.deltaY); draw(); }, {passive: false});
for (const box of document.querySelectorAll('input[data-layer]'))
  box.addEventListener('change', () => {
  for (const L of layers) if (L.name === box.dataset.layer) L.visible = box.checked; draw(); });
document.getElementById('frames-box').addEventListener('change', e => {
  showFrames = e.target.checked; draw(); });
// colour bar
const bar = document.getElementById('colourbar'), bc = bar.getContext('2d');
for (let x = 0; x < bar.width; x++) { const c = viridis(x / (bar.width - 1));
  bc.fillStyle = `rgb(${c.map(Math.round).join(',')})`; bc.fillRect(x, 0, 1, bar.height); }
draw();
})();
"""


def _bone_table(rows: list[list]) -> str:
    """The per-bone table, rows of suspect and failed bones marked."""
    out = _table(rows, ["bone", "mean (mm)", "p95 (mm)", "verdict", "on target", "overlap",
                        "coverage", "why"])
    for r in rows:
        if r[3] in ("suspect", "failed"):
            out = out.replace(f"<tr><td>{html.escape(r[0])}</td>",
                              f'<tr class="bad"><td>{html.escape(r[0])}</td>', 1)
    return out


def _page(data: dict) -> str:
    esc = html.escape
    m = data["metrics"]
    summary = [
        ["bones / vertices / joints / frames",
         f"{data['model']['bones']} / {data['model']['vertices']} / "
         f"{data['model']['joints']} / {data['model']['frames']}"],
        ["result -> target mean (mm)", _fmt(m.get("to_target_mean_mm"))],
        ["result -> target p95 (mm)", _fmt(m.get("to_target_p95_mm"))],
        ["target -> result mean (mm)", _fmt(m.get("target_to_result_mean_mm"))],
        ["all joints within limits", _fmt(m.get("joints_within_limits"))],
        ["iterations", _fmt(m.get("iterations"))],
        ["total time (s)", _fmt((m.get("timings") or {}).get("total_s"), 2)],
    ]
    truth = m.get("truth") or {}
    for key in ("vertex_error_mean_mm", "vertex_error_p95_mm", "joint_angle_error_median_deg",
                "joint_angle_error_max_deg", "joint_angle_error_fixed_max_deg"):
        if key in truth:
            summary.append([f"vs ground truth: {key.replace('_', ' ')}", _fmt(truth[key])])
    verdict = m.get("verdict") or {}
    if verdict:
        summary.insert(0, ["verdict (without ground truth)",
                           f"{verdict['status']} — match tolerance "
                           f"{_fmt(verdict.get('tolerance_mm'), 2)} mm"])
        for reason in verdict.get("reasons", []):
            summary.insert(1, ["verdict: run", reason])
        for note in verdict.get("notes", []):
            summary.insert(1, ["verdict: note", note])
    if m.get("schedule"):
        summary.append(["schedule", m["schedule"]])
    rated = {b["bone"]: b for b in verdict.get("bones", [])}
    bones = []
    for b in data["bones"]:
        v = rated.get(b["bone"], {})
        bones.append([b["bone"], _fmt(b.get("mean_mm")), _fmt(b.get("p95_mm")),
                      v.get("status", "-"), _fmt(v.get("matched"), 2), _fmt(v.get("overlap"), 2),
                      _fmt(v.get("coverage"), 2), "; ".join(v.get("reasons", []))])
    joints = []
    for j in data["joints"]:
        joints.append([j["joint"], j["parent"], j["child"], j["dofs"],
                       " ".join(f"{a:.1f}" for a in j["rotation_deg"]), _fmt(j["shift_mm"], 2),
                       _fmt(j["limit_value"]), _fmt(j["valid"]),
                       " ".join(f"{a:.0f}/{b:.0f}" for a, b in j["limits_deg"])])
    joint_table = _table(joints, ["joint", "parent", "child", "DoFs", "rotation x y z (deg)",
                                  "shift (mm)", "f(r)", "valid", "limits x+/x- y+/y- z+/z-"])
    # mark invalid joints
    for j in data["joints"]:
        if not j["valid"]:
            joint_table = joint_table.replace(f"<tr><td>{esc(j['joint'])}</td>",
                                              f'<tr class="bad"><td>{esc(j["joint"])}</td>', 1)
    boxes = "".join(
        f'<label><input type="checkbox" data-layer="{esc(L["name"])}"'
        f'{" checked" if L["visible"] else ""}> {esc(L["name"])}'
        f" ({L['n_faces']} triangles)</label>" for L in data["layers"])
    images = "".join(f'<h3>{esc(k.replace("_", " "))}.png</h3><img alt="{esc(k)}" src="{v}">'
                     for k, v in data["images"].items())
    notes = []
    if not data["has_target"]:
        notes.append("the folder has no target.ply: colours are per-bone means, no target layer")
    if not data["has_source"]:
        notes.append("the folder has no source/ template: no template layer")
    payload = json.dumps({k: data[k] for k in ("layers", "frames", "axis_length", "error")},
                         separators=(",", ":")).replace("</", "<\\/")
    err = data["error"]
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<title>{esc(data['title'])}</title><style>{_CSS}</style></head>
<body>
<h1>{esc(data['title'])}</h1>
{''.join(f'<p><em>Note: {esc(n)}.</em></p>' for n in notes)}
<h2>3D view</h2>
<div class="controls">{boxes}<label><input type="checkbox" id="frames-box" checked> joint
frames (x red, y green, z blue)</label></div>
<canvas id="view" width="900" height="620"></canvas>
<div class="bar">0 mm <canvas id="colourbar" width="240" height="12"></canvas>
{err['vmax']:.2f} mm &nbsp; colour: {esc(err['kind'])}; mean {err['mean']:.3f} mm,
p95 {err['p95']:.3f} mm. Drag to turn, wheel to zoom.</div>
<h2>Summary</h2>{_table(summary, ["quantity", "value"])}
<h2>Convergence</h2>{_svg_convergence(data['history'])}
<h2>Per bone: distance to the target and verdict</h2><div class="scroll">
{_bone_table(bones)}</div>
<h2>Per joint: the result's rotation and limits</h2><div class="scroll">{joint_table}</div>
<h2>Pictures</h2>{images or '<p>No PNG pictures in the folder.</p>'}
<script type="application/json" id="skelmorph-data">{payload}</script>
<script>{_JS}</script>
</body></html>
"""


def write_report(result_dir, out_html, *, max_faces: int = 30_000) -> Path:
    """Write the self-contained HTML report of a registration folder (module doc)."""
    out = Path(out_html)
    data = report_data(result_dir, max_faces=max_faces)
    return write_text_atomic(out, _page(data))

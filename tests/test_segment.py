"""``skelmorph segment``: template registration into CT images with image correspondences."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest

from skelmorph.cli import main as cli_main
from skelmorph.formats.images import (
    ImageError,
    Volume,
    labels_to_meshes,
    load_image,
    resample_labels,
)
from skelmorph.formats.native import save_native
from skelmorph.frames import with_positions
from skelmorph.metrics import per_bone_surface_metrics
from skelmorph.model import Template, TemplateError
from skelmorph.registration import load_config
from skelmorph.segment import (
    IMAGE_LEVELS,
    IMAGE_TOLERANCE_MM,
    RobustCorrespondences,
    image_config,
    segment,
    write_segmentation,
)

BONES = ("talus_r", "calcn_r")


def _subject(lowerlimb: Path, name: str) -> Template:
    from skelmorph.cohort import select_bones
    from skelmorph.formats.opensim import load_osim

    t = load_osim(lowerlimb / f"automatic_{name}.osim", missing_geometry="skip")
    return select_bones(t, list(BONES))


@pytest.fixture(scope="module")
def phantoms(lowerlimb: Path):
    """Template = ICL_MRI talus + calcaneus (decimated) in its 1.5 mm CT phantom; target =
    LHDL_CT's (another subject, another scanner frame) with its exact labels."""
    from skelmorph.datasets import decimate
    from skelmorph.simulate.phantom import ct_phantom

    ref, tgt = _subject(lowerlimb, "ICL_MRI"), _subject(lowerlimb, "LHDL_CT")
    template = decimate(ref, 1500)
    ref_img, _ = ct_phantom([ref.bone_mesh(b) for b in range(2)], spacing=1.5, seed=1)
    tgt_img, tgt_lab = ct_phantom([tgt.bone_mesh(b) for b in range(2)], spacing=1.5, seed=2)
    return template, ref_img, tgt_img, tgt_lab, tgt


def test_phantom_segmentation_other_subject(phantoms, tmp_path: Path):
    template, ref_img, tgt_img, tgt_lab, tgt = phantoms
    cfg = {"segment": {"start": "threshold", "start_threshold": 200.0},
           "schedule": {"max_iterations": 6}}
    result = segment(template, ref_img, tgt_img, config=cfg, ground_truth=tgt_lab)
    truth = {n: tgt.bone_mesh(n) for n in BONES}  # the true meshes (not label surfaces)
    start = per_bone_surface_metrics(result.start_positions, template, truth)
    after = per_bone_surface_metrics(result.template.rest, template, truth)
    start_mean = np.mean([r["mean"] for r in start])
    after_mean = np.mean([r["mean"] for r in after])
    # the threshold start is a few mm off; image registration must clearly improve on it
    assert after_mean < 0.6 * start_mean, (start_mean, after_mean)  # measured 2.34 -> 0.92
    assert after_mean < 1.5
    assert all(r["mean"] < 2.0 for r in after)
    rows = result.metrics["bones"]
    assert [r["bone"] for r in rows] == list(BONES)
    assert all(r["dice"] > 0.7 for r in rows)
    assert abs(result.metrics["mean_distance"] - np.mean([r["mean"] for r in rows])) < 1e-9
    # the label volume: on the target grid, bone b -> b + 1
    assert result.labels.shape == tgt_img.shape
    assert set(np.unique(result.labels.data)) == {0, 1, 2}
    # the output folder
    out = write_segmentation(result, tmp_path / "seg")
    for name in ("model", "labels.nii.gz", "meshes", "metrics.json", "registration.png",
                 "convergence.png", "overlay.png"):
        assert (out / name).exists(), name
    assert len(list((out / "meshes").glob("*.ply"))) == 2
    back = load_image(out / "labels.nii.gz")
    assert np.array_equal(back.data, result.labels.data)
    assert np.allclose(back.affine, tgt_img.affine, atol=1e-4)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["bones"][0]["bone"] == "talus_r"
    # a rewrite over an earlier output is allowed; over other data it is refused
    write_segmentation(result, out, pictures=False)
    other = tmp_path / "other"
    other.mkdir()
    (other / "keep.txt").write_text("x")
    with pytest.raises(TemplateError, match="not an earlier skelmorph output"):
        write_segmentation(result, other, pictures=False)


def test_bad_inputs_are_one_line_errors(phantoms, tmp_path: Path):
    template, ref_img, tgt_img, tgt_lab, _ = phantoms
    far = template.with_rest(template.rest + 1000.0)
    with pytest.raises(TemplateError, match="inside the image") as exc:
        segment(far, ref_img, tgt_img)
    assert "\n" not in str(exc.value)
    with pytest.raises(TemplateError, match="start_threshold"):
        segment(template, ref_img, tgt_img, config={"segment": {"start": "threshold"}})
    with pytest.raises(TemplateError, match="unknown feature"):
        segment(template, ref_img, tgt_img, feature="edge")
    with pytest.raises(TemplateError, match="unknown key 'bogus' in \\[segment\\]"):
        image_config({"segment": {"bogus": 1}})
    # an image file with no orientation: load_image's one-line error, named by role
    nib = pytest.importorskip("nibabel")
    img = nib.Nifti1Image(np.zeros((4, 5, 6), np.float32), np.eye(4))
    img.set_qform(None, code=0)
    img.set_sform(None, code=0)
    path = tmp_path / "noframe.nii"
    nib.save(img, str(path))
    with pytest.raises(ImageError, match="target image: noframe.nii: unknown direction") as exc:
        segment(template, ref_img, path)
    assert "\n" not in str(exc.value)
    raw = bytearray(path.read_bytes())
    raw[80:92] = struct.pack("<3f", 0, 0, 0)
    path.write_bytes(bytes(raw))
    with pytest.raises(ImageError, match="no spacing"):
        segment(template, path, tgt_img)
    with pytest.raises(ImageError, match="no spacing"):
        Volume(np.zeros((3, 3, 3)), np.diag([0.0, 1, 1, 1]))
    # an empty label of the ground truth
    empty = tgt_lab.like(np.where(tgt_lab.data == 2, 0, tgt_lab.data))
    cfg = {"levels": [{"kind": "bones"}], "schedule": {"max_iterations": 1}}
    with pytest.raises(ImageError, match="label 2 \\(bone 'calcn_r'\\) is empty"):
        segment(template, ref_img, ref_img, config=cfg, ground_truth=empty)


def test_image_config_defaults():
    cfg, opts = image_config(None)
    assert [lv["kind"] for lv in cfg["levels"]] == [lv["kind"] for lv in IMAGE_LEVELS]
    assert opts["feature"] == "auto" and opts["start"] == "identity"
    cfg, opts = image_config({"segment": {"feature": "profiles"},
                              "schedule": {"max_iterations": 3}})
    assert opts["feature"] == "profiles" and cfg["schedule"]["max_iterations"] == 3
    # the other defaults stay
    assert cfg["schedule"]["tolerance"] == load_config()["schedule"]["tolerance"]
    # whether the user set [initial] scale travels in the options (segment frees the
    # edges' skeleton scale only when the user did not choose)
    assert not opts["initial_scale_given"]
    assert image_config({"initial": {"scale": False}})[1]["initial_scale_given"]
    with pytest.raises(TemplateError, match="carry_contrast_ratio"):
        image_config({"segment": {"carry_contrast_ratio": 0.9}})
    assert opts["edge_closest"] and opts["edge_blend"] < 0  # backward term off
    for bad in ({"edge_blend": 1.5}, {"edge_normal_min": 2.0}):
        with pytest.raises(TemplateError, match="edge_blend"):
            image_config({"segment": bad})


def test_image_schedule_follows_the_bone_size(phantoms):
    """Long bones (the surface registration's rule) get the finer long-bone levels and no
    constrained pose; small bones the image defaults; given levels win."""
    template = phantoms[0]  # talus + foot: median bone size 160 mm
    cfg, opts = image_config(None, template)
    assert cfg["levels"] == load_config("lowerlimb")["levels"]
    assert [lv["cluster_size_relative"] for lv in cfg["levels"][2:]] == [
        0.3, 0.15, 0.08, 0.04, 0.02]
    assert cfg["schedule"]["pose"] is False and opts["image_schedule"].startswith("image long")
    # ... and stop at a finer tolerance (the toes), unless the user sets one
    assert cfg["schedule"]["tolerance"] == IMAGE_TOLERANCE_MM
    assert IMAGE_TOLERANCE_MM < load_config()["schedule"]["tolerance"]
    cfg_user, _ = image_config({"schedule": {"tolerance": 0.05}}, template)
    assert cfg_user["schedule"]["tolerance"] == 0.05
    small = with_positions(template, 0.3 * template.rest)
    cfg, opts = image_config(None, small)
    assert len(cfg["levels"]) == len(IMAGE_LEVELS) and cfg["schedule"]["pose"] is True
    assert cfg["schedule"]["tolerance"] == load_config()["schedule"]["tolerance"]
    assert opts["image_schedule"] == "image default"
    cfg, opts = image_config({"levels": [{"kind": "bones"}]}, template)
    assert [lv["kind"] for lv in cfg["levels"]] == ["bones"]
    assert opts["image_schedule"] == "given levels"


class _Fixed:
    def __init__(self, displacement, valid):
        from skelmorph.correspond.image import ImageMatches

        self.m = ImageMatches(displacement, valid, np.ones(len(valid)))

    def __call__(self, positions, progress=0.0):
        return self.m


def _median(xs):
    xs = sorted(xs)
    n = len(xs)
    return xs[n // 2] if n % 2 else 0.5 * (xs[n // 2 - 1] + xs[n // 2])


@pytest.mark.parametrize("floor", [0.0, 3.0])
def test_robust_correspondences_match_a_loop(floor: float):
    """Median / MAD rejection (issue 15) against a plain-Python loop."""
    rng = np.random.default_rng(3)
    disp = rng.normal(size=(200, 3))
    disp[:5] = 50.0 * disp[:5] / np.linalg.norm(disp[:5], axis=1)[:, None]  # outliers
    valid = rng.random(200) > 0.1
    valid[:5] = True
    m = RobustCorrespondences(_Fixed(disp, valid), kappa=2.0, floor_mm=floor)(
        np.zeros((200, 3)))
    lengths = [float(np.sqrt(sum(c * c for c in d))) for d, v in zip(disp, valid, strict=True) if v]
    med = _median(lengths)
    mad = 1.4826 * _median([abs(x - med) for x in lengths])
    gate = med + max(2.0 * mad, floor)
    for i in range(200):
        keep = bool(valid[i]) and float(np.linalg.norm(disp[i])) <= gate + 1e-9
        assert m.valid[i] == keep
        assert np.allclose(m.displacement[i], disp[i] if keep else 0.0)
    assert not m.valid[:5].any()


def test_robust_statistics_resist_a_neighbouring_bone():
    """A third of the matches on a bone 12 mm away: mean + 2.5 std lets them through, the
    median / MAD gate does not."""
    rng = np.random.default_rng(4)
    n = 300
    disp = np.zeros((n, 3))
    disp[:, 0] = rng.normal(1.0, 0.3, n)
    disp[:100, 0] = 12.0 + rng.normal(0, 0.3, 100)
    lengths = np.abs(disp[:, 0])
    assert (lengths[:100] <= lengths.mean() + 2.5 * lengths.std()).all()  # the old rule
    m = RobustCorrespondences(_Fixed(disp, np.ones(n, bool)), kappa=2.5)(np.zeros((n, 3)))
    assert not m.valid[:100].any() and m.valid[100:].mean() > 0.95
    # the gate only where ``reject(progress)`` holds (kappa_levels = "rigid")
    gated = RobustCorrespondences(_Fixed(disp, np.ones(n, bool)), kappa=2.5,
                                  reject=lambda p: p < 0.5)
    assert not gated(np.zeros((n, 3)), 0.2).valid[:100].any()
    assert gated(np.zeros((n, 3)), 0.8).valid.all()
    _, opts = image_config(None)
    assert opts["kappa_levels"] == "all"
    with pytest.raises(TemplateError, match="kappa_levels"):
        image_config({"segment": {"kappa_levels": "some"}})


def test_grouped_median_and_per_bone_gate_match_a_loop():
    """Per-bone median / MAD gate (issue 15) against plain-Python loops."""
    from skelmorph.segment import gate_limits, grouped_median

    rng = np.random.default_rng(7)
    vals, groups = rng.normal(size=301), rng.integers(0, 9, 301)
    groups[groups == 4] = 5  # an empty group
    med, count = grouped_median(vals, groups, 9)
    for g in range(9):
        xs = [float(v) for v, k in zip(vals, groups, strict=True) if k == g]
        assert count[g] == len(xs)
        assert (np.isnan(med[g]) if not xs else med[g] == pytest.approx(_median(xs)))
    bone = np.repeat([0, 1, 2], [250, 140, 6])  # bone 2: too few matches of its own
    length = np.abs(rng.normal(1.0, 0.3, len(bone)))
    length[bone == 1] += 6.0  # a bone that must move 6 mm more than the others
    limit = gate_limits(length, 2.5, 1.0, bone)
    g_med = _median(list(length))
    g_mad = 1.4826 * _median([abs(x - g_med) for x in length])
    for i in range(len(bone)):
        mine = [float(length[j]) for j in range(len(bone)) if bone[j] == bone[i]]
        if len(mine) >= 10:
            m = _median(mine)
            want = m + max(2.5 * 1.4826 * _median([abs(x - m) for x in mine]), 1.0)
        else:
            want = g_med + max(2.5 * g_mad, 1.0)
        assert limit[i] == pytest.approx(want)
    far = bone == 1
    assert (length[far] <= limit[far]).mean() > 0.95  # that bone is kept by its own gate
    glob = gate_limits(length, 2.5, 1.0)
    assert (length[far] <= glob[far]).mean() < 0.05  # ... and cut by one global gate
    spike = length.copy()
    spike[0] = 7.0  # unlike the rest of its bone: still cut
    assert spike[0] > gate_limits(spike, 2.5, 1.0, bone)[0]
    m = RobustCorrespondences(_Fixed(np.column_stack([spike, np.zeros((len(bone), 2))]),
                                     np.ones(len(bone), bool)), kappa=2.5, floor_mm=1.0,
                              groups=bone)(np.zeros((len(bone), 3)))
    assert np.array_equal(m.valid, spike <= gate_limits(spike, 2.5, 1.0, bone) + 1e-9)
    assert image_config(None)[1]["gate_per_bone"] is True


def test_leash_grows_with_the_lever_arm():
    """The leash: ``leash_mm + relative x`` distance to the bone's start centroid, per vertex
    (against a loop), and a goal beyond it is dropped."""
    from skelmorph.segment import leash_radii

    rng = np.random.default_rng(8)
    x = rng.normal(size=(60, 3)) * 30.0
    vb = np.repeat([0, 1], 30)
    r = leash_radii(x, vb, 2, 10.0, 0.1)
    for i in range(60):
        c = x[vb == vb[i]].mean(0)
        assert r[i] == pytest.approx(10.0 + 0.1 * float(np.linalg.norm(x[i] - c)))
    assert not leash_radii(x, vb, 2, 0.0, 0.1).any()
    disp = np.zeros((60, 3))
    disp[:, 0] = r - 0.5
    disp[:5, 0] = r[:5] + 0.5
    m = RobustCorrespondences(_Fixed(disp, np.ones(60, bool)), kappa=0.0, start=x,
                              leash_mm=r)(x)
    assert not m.valid[:5].any() and m.valid[5:].all()
    with pytest.raises(TemplateError, match="leash_relative"):
        image_config({"segment": {"leash_relative": -1.0}})


def test_scale_guard_keeps_the_skeleton_scale():
    """Matches that would shrink the template to 45 %: the guard limits the fitted scale
    to 0.7 of the start and keeps the rotation and translation of the fit."""
    from skelmorph.geometry.rigid import kabsch
    from skelmorph.geometry.rotations import rotvec_to_matrix

    rng = np.random.default_rng(5)
    x = rng.normal(size=(400, 3)) * [20.0, 12.0, 8.0]
    R = rotvec_to_matrix(np.array([0.05, -0.02, 0.03]))
    goal = 0.45 * x @ R.T + [1.0, 2.0, -1.0]
    valid = np.ones(len(x), bool)
    guard = RobustCorrespondences(_Fixed(goal - x, valid), kappa=0.0, start=x,
                                  scale_bounds=(0.7, 1.4), guard=lambda p: True)
    m = guard(x)
    S = kabsch(x, x + m.displacement, scale=True)
    s = np.cbrt(np.linalg.det(S[:3, :3]))
    S_free = kabsch(x, goal, scale=True)
    assert s == pytest.approx(0.7, abs=1e-9)
    assert np.allclose(S[:3, :3] / s, S_free[:3, :3] / 0.45, atol=1e-9)  # same rotation
    c = x.mean(0)
    assert np.allclose(S[:3, :3] @ c + S[:3, 3], S_free[:3, :3] @ c + S_free[:3, 3])
    # outside the guarded level, or within the bounds, the matches are untouched
    off = RobustCorrespondences(_Fixed(goal - x, valid), kappa=0.0, start=x,
                                scale_bounds=(0.7, 1.4), guard=lambda p: False)(x)
    assert np.allclose(off.displacement, goal - x)
    near = 0.9 * x @ R.T
    inside = RobustCorrespondences(_Fixed(near - x, valid), kappa=0.0, start=x,
                                   scale_bounds=(0.7, 1.4), guard=lambda p: True)(x)
    assert np.allclose(inside.displacement, near - x)


def test_level_ranges_follow_clusters_and_voxels():
    from skelmorph.segment import LevelRange, level_ranges

    _, opts = image_config(None)
    ranges = level_ranges(IMAGE_LEVELS, 60.0, 1.0, opts)
    assert ranges[0] == ranges[1] == opts["range_start_mm"]  # skeleton, bones
    assert ranges[2:] == pytest.approx([min(10.0, 0.25 * r * 60.0) if 0.25 * r * 60 > 2
                                        else 2.0 for r in (0.6, 0.35, 0.2, 0.12, 0.07)])
    assert ranges[-1] == 2.0  # 2 voxels at 1 mm
    coarse = level_ranges(IMAGE_LEVELS, 60.0, 3.0, opts)
    assert min(coarse) == 6.0 and max(coarse) == 10.0  # 2 voxels at 3 mm, start range
    assert all(a >= b for a, b in zip(ranges[:-1], ranges[1:], strict=True))  # never widens
    lr = LevelRange(ranges)
    n = len(ranges)
    for li in range(n):
        for it, n_it in ((0, 30), (29, 30), (3, 7)):
            assert lr((li + it / n_it) / n) == ranges[li]


def _segment_with_truth(tmp_path: Path, ct: Path, seg: Path, placed: str, out: Path) -> int:
    """``skelmorph segment`` of ``tmp_path/template`` in ``ct`` (reference = target), the
    reference placement ``tmp_path/placed``, truth ``seg`` with ``ids.json``, ``cfg.toml``."""
    return cli_main(["segment", str(tmp_path / "template"), "--reference", str(ct), str(ct),
                     "-o", str(out), "--reference-positions", str(tmp_path / placed),
                     "--truth", str(seg), "--truth-ids", str(tmp_path / "ids.json"),
                     "--config", str(tmp_path / "cfg.toml"), "--no-pictures"])


def test_real_ct_vertebrae_cli(shared_data: Path, tmp_path: Path):
    """Real 3 mm CT: three vertebra label surfaces as the template, moved by a known small
    rigid motion each plus a global shift, brought back by the CLI (reference = the scan)."""
    from skelmorph.geometry.rotations import rotvec_to_matrix

    ct = shared_data / "ct" / "example_ct.nii.gz"
    seg = shared_data / "ct" / "example_ct_totalseg.nii.gz"
    ids = {28: "vertebrae_L4", 29: "vertebrae_L3", 30: "vertebrae_L2"}
    meshes = labels_to_meshes(load_image(seg), ids)
    placed = Template.from_bones([(n, v, f) for n, (v, f) in meshes.items()])
    moved = placed.rest.copy()
    for b, axis in enumerate(np.eye(3)):
        idx = placed.vertex_bone == b
        c = moved[idx].mean(0)
        moved[idx] = (moved[idx] - c) @ rotvec_to_matrix(np.radians(3.0) * axis).T + c
    moved += np.array([3.0, -2.0, 2.0])
    save_native(with_positions(placed, moved), tmp_path / "template")
    save_native(placed, tmp_path / "placed")
    (tmp_path / "ids.json").write_text(json.dumps({str(k): v for k, v in ids.items()}))
    (tmp_path / "cfg.toml").write_text(
        "[segment]\nsigma0_mm = 3.0\n[schedule]\nmax_iterations = 12\n"
        "[[levels]]\nkind = \"bones\"\n[[levels]]\nkind = \"clusters\"\n"
        "cluster_size_relative = 0.35\n")
    out = tmp_path / "out"
    assert _segment_with_truth(tmp_path, ct, seg, "placed", out) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    start = per_bone_surface_metrics(moved, placed, meshes)
    start_mean = np.mean([r["mean"] for r in start])
    assert start_mean > 1.5
    # reference = target = the scan: the known motion is undone to well below a voxel
    assert metrics["mean_distance"] < 0.5, (start_mean, metrics["mean_distance"])
    assert (out / "model").is_dir() and (out / "labels.nii.gz").is_file()
    # a template outside the scan: one line on stderr, exit code 2
    save_native(with_positions(placed, moved + 2000.0), tmp_path / "far")
    rc = cli_main(["segment", str(tmp_path / "far"), "--reference", str(ct), str(ct),
                   "-o", str(tmp_path / "out2"), "--reference-positions",
                   str(tmp_path / "placed"), "--no-pictures"])
    assert rc == 2


def test_worse_than_its_start_fails_with_exit_code_3(shared_data: Path, tmp_path: Path,
                                                     capsys):
    """Real 3 mm CT: the template starts *on* its true label surfaces but its features are
    learnt 3 mm off them (a wrong reference placement), so the registration walks away
    from the truth: with ``--truth`` every bone that ends farther from the truth than its
    start is ``failed`` (never ok), one warning line each, exit code 3."""
    ct = shared_data / "ct" / "example_ct.nii.gz"
    seg = shared_data / "ct" / "example_ct_totalseg.nii.gz"
    ids = {29: "vertebrae_L3", 30: "vertebrae_L2"}
    meshes = labels_to_meshes(load_image(seg), ids)
    placed = Template.from_bones([(n, v, f) for n, (v, f) in meshes.items()])
    save_native(placed, tmp_path / "template")
    save_native(with_positions(placed, placed.rest + np.array([3.0, -2.0, 2.0])),
                tmp_path / "wrong")
    (tmp_path / "ids.json").write_text(json.dumps({str(k): v for k, v in ids.items()}))
    (tmp_path / "cfg.toml").write_text(
        "[segment]\nsigma0_mm = 3.0\n[schedule]\nmax_iterations = 8\n"
        "[[levels]]\nkind = \"bones\"\n")
    out = tmp_path / "out"
    rc = _segment_with_truth(tmp_path, ct, seg, "wrong", out)
    metrics = json.loads((out / "metrics.json").read_text())
    worse = [r["bone"] for r in metrics["bones"] if r["mean"] > r["start_mean"]]
    assert worse, metrics["bones"]  # the wrong reference did drive bones off the truth
    for name in worse:
        assert metrics["verdicts"][name] == "failed"
        assert "worse than its start" in metrics["verdict_reasons"][name]
    assert metrics["verdict"] == "failed" and rc == 3
    err = capsys.readouterr().err
    assert sum(line.startswith("warning: ") for line in err.splitlines()) >= len(worse)


def test_image_checks_truth_overrides_the_label_free_measures():
    from skelmorph.verdict import image_bone_checks, image_verdicts

    sim0, sim1 = np.array([0.1, 0.1, 0.1]), np.array([0.3, 0.3, 0.05])
    size = np.array([1.0, 1.0, 1.0])
    # label-free: similarity fell for bone 2 only
    assert image_verdicts(sim0, sim1, size, 0.9) == ["ok", "ok", "failed"]
    # with a truth: bone 1 improved its similarity but ended farther than it started
    checks = image_bone_checks(sim0, sim1, size, 0.9, start_truth_mm=np.array([2.0, 1.7, 3.0]),
                               final_truth_mm=np.array([1.0, 2.5, np.nan]))
    assert [c[0] for c in checks] == ["ok", "failed", "failed"]
    assert "1.70 -> 2.50 mm" in checks[1][1] and "similarity fell" in checks[2][1]


def test_intensity_mode_finds_ct_in_a_crop_without_air(shared_data: Path):
    """A real CT cropped around one vertebra holds fat but no air: still CT (the rule before,
    0.1st percentile < -500 HU, called it MRI); the real MRI stays MRI, whole and cropped."""
    from skelmorph.segment import crop_volume, intensity_mode

    ct = load_image(shared_data / "ct" / "example_ct.nii.gz")
    labels = load_image(shared_data / "ct" / "example_ct_totalseg.nii.gz")
    idx = np.argwhere(np.asarray(labels.data) == 29).astype(float)  # L3
    crop = crop_volume(ct, labels.index_to_world(idx), 10.0)
    assert np.percentile(np.asarray(crop.data), 0.1) > -500  # no air in the crop
    assert intensity_mode(ct, "auto") == "ct" and intensity_mode(crop, "auto") == "ct"
    mr = load_image(shared_data / "ct" / "example_mr_sm.nii.gz")
    centre = mr.index_to_world((np.array(mr.shape, float) - 1) / 2)
    assert intensity_mode(mr, "auto") == "mri"
    assert intensity_mode(crop_volume(mr, centre[None], 30.0), "auto") == "mri"
    assert intensity_mode(crop, "mri") == "mri"  # an explicit mode is kept


def test_auto_feature_reads_edges_across_ct_scans(shared_data: Path):
    """``feature = "auto"``: a CT template from a scan of another voxel size gets the
    Hounsfield edges (and a scaled skeleton level), the same scan or the same voxel size
    the learnt moments, an MRI never the edges. Real 3 mm CT: L3's label surface
    (reference = the scan) onto L2 in the scan resampled to 1.5 mm (trilinear, another
    voxel size), started 3 mm off: it ends nearer L2."""
    from skelmorph.segment import (
        choose_feature,
        crop_volume,
        learnt_features_carry,
        same_scan,
    )

    ct = load_image(shared_data / "ct" / "example_ct.nii.gz")
    labels = load_image(shared_data / "ct" / "example_ct_totalseg.nii.gz")
    meshes = labels_to_meshes(labels, {29: "vertebra", 30: "L2"})
    template = Template.from_bones([("vertebra", *meshes["vertebra"])])
    box = crop_volume(ct, meshes["L2"][0], 30.0)
    A = box.affine.copy()
    A[:3, :3] *= 0.5  # a 1.5 mm grid over the same box
    fine = Volume(np.zeros(2 * np.array(box.shape) - 1, np.int16), A)
    pts = fine.index_to_world(np.argwhere(np.ones(fine.shape, bool)).astype(float))
    target = fine.like(np.rint(ct.sample(pts)).astype(np.int16).reshape(fine.shape))
    truth = resample_labels(labels, fine)
    assert same_scan(ct, ct.like(np.asarray(ct.data).copy())) and not same_scan(ct, box)
    assert learnt_features_carry(ct, box)["carries"]
    assert not learnt_features_carry(ct, target)["carries"]
    assert choose_feature("auto", "ct", False) == "edges"
    assert choose_feature("auto", "ct", True) == "moments"
    assert choose_feature("auto", "mri", False) == "moments"
    assert choose_feature("profiles", "ct", False) == "profiles"
    with pytest.raises(ImageError, match="reads Hounsfield units"):
        choose_feature("edges", "mri", False)
    T0 = np.eye(4)
    T0[:3, 3] = meshes["L2"][0].mean(0) - template.rest.mean(0) + [2.0, -2.0, 1.0]
    cfg = {"schedule": {"max_iterations": 8}}
    res = segment(template, ct, target, initial_transform=T0, config=cfg,
                  ground_truth=truth, truth_ids={30: "vertebra"})
    assert res.metrics["feature"] == "edges"
    assert res.metrics["fill_unmatched_sweeps"] == 10  # the target's 1.5 mm voxels
    assert res.metrics["edge_points"] > 1000  # the target's 200 HU edge near the start
    start = res.metrics["bones"][0]["start_mean"]
    # measured 2.36 -> 1.05 mm (feature = "moments": 1.03; a resampled copy of one scan)
    assert res.metrics["mean_distance"] < 0.55 * start, (start, res.metrics["mean_distance"])
    assert res.metrics["verdict"] != "failed"


def _l3_on_l2(shared_data: Path):
    """(3 mm CT, labels, L3's label template, its 3 mm-off start on L2)."""
    ct = load_image(shared_data / "ct" / "example_ct.nii.gz")
    labels = load_image(shared_data / "ct" / "example_ct_totalseg.nii.gz")
    meshes = labels_to_meshes(labels, {29: "vertebra", 30: "L2"})
    template = Template.from_bones([("vertebra", *meshes["vertebra"])])
    start = template.rest + (meshes["L2"][0].mean(0) - template.rest.mean(0)
                             + np.array([2.0, -2.0, 1.0]))
    return ct, labels, template, start


def test_band_contrast_matches_map_coordinates(shared_data: Path):
    """The band contrast (read from a crop of the band) equals p95 - p50 of the same band
    points interpolated in the whole volume by scipy (an independent trilinear)."""
    from scipy import ndimage

    from skelmorph.geometry.mesh import vertex_normals
    from skelmorph.segment import band_contrast

    ct, _, template, _ = _l3_on_l2(shared_data)
    v, f = template.rest, template.faces
    n = vertex_normals(v, f)
    n = n / np.linalg.norm(n, axis=1)[:, None]
    pts = (v[:, None, :] + np.linspace(-8.0, 8.0, 9)[None, :, None] * n[:, None, :])
    idx = ct.world_to_index(pts.reshape(-1, 3)).T
    vals = ndimage.map_coordinates(np.asarray(ct.data, np.float64), idx, order=1,
                                   mode="constant", cval=np.nan)
    p50, p95 = np.percentile(vals[np.isfinite(vals)], [50, 95])
    assert band_contrast(ct, v, f, 8.0) == pytest.approx(p95 - p50, abs=1e-3)


def test_learnt_features_carry_only_with_the_same_edge_contrast(shared_data: Path):
    """Label-free on the target: real 3 mm CT, L3's template on its label surface, the
    start 3 mm off L2. Another "scan" of one voxel size with its own noise (the scan +
    Gaussian noise, sigma 15 HU) keeps the contrast (carries: the moments); one whose
    bone reads 1.6 x brighter above 0 HU (another scanner's cortex) does not (the edges),
    and ``segment`` names the choice."""
    from skelmorph.segment import choose_feature, learnt_features_carry

    ct, labels, template, start = _l3_on_l2(shared_data)
    data = np.asarray(ct.data, np.float64)
    noisy = ct.like(data + np.random.default_rng(3).normal(0.0, 15.0, data.shape))
    bright = ct.like(np.where(data > 0, 1.6 * data, data))
    kw = {"reference_positions": template.rest, "start": start, "faces": template.faces}
    same = learnt_features_carry(ct, noisy, **kw)
    other = learnt_features_carry(ct, bright, **kw)
    assert same["carries"] and 1 / 1.2 < same["contrast_ratio"] < 1.2, same
    assert not other["carries"] and other["contrast_ratio"] > 1.3, other
    assert learnt_features_carry(ct, bright, **kw, mode="mri")["carries"]  # HU only
    assert not learnt_features_carry(ct, bright, **kw, contrast_ratio=1.2)["carries"]
    assert learnt_features_carry(ct, bright, **kw, contrast_ratio=3.0)["carries"]
    assert choose_feature("auto", "ct", other["carries"]) == "edges"
    T0 = np.eye(4)
    T0[:3, 3] = start[0] - template.rest[0]
    cfg = {"schedule": {"max_iterations": 2}}
    res = segment(template, ct, bright, initial_transform=T0, config=cfg)
    assert res.metrics["feature"] == "edges"
    assert res.metrics["feature_choice"]["carries"] is False
    assert res.metrics["intensity"]["reference"] == {"intensity": "not read (edges)"}
    assert res.metrics["fill_unmatched_sweeps"] == 0  # 3 mm voxels: no fill-in


def test_fill_unmatched_matches_a_loop_and_moves_with_the_neighbours():
    """The harmonic fill-in equals a vertex-by-vertex Jacobi loop; matched vertices keep
    their displacement; on a mesh where only one end is matched with a uniform shift, the
    unmatched vertices next to it take nearly that shift (not 0: no pinning), farther ones
    less; no sweeps (or nothing matched) leaves the unmatched at 0."""
    from skelmorph.geometry.mesh import vertex_adjacency
    from skelmorph.segment import fill_unmatched

    n_x, n_y = 12, 3  # a strip of triangles
    grid = np.arange(n_x * n_y).reshape(n_x, n_y)
    faces = np.concatenate([np.stack([grid[:-1, :-1].ravel(), grid[1:, :-1].ravel(),
                                      grid[:-1, 1:].ravel()], 1),
                            np.stack([grid[1:, :-1].ravel(), grid[1:, 1:].ravel(),
                                      grid[:-1, 1:].ravel()], 1)])
    n = n_x * n_y
    rng = np.random.default_rng(0)
    disp = rng.normal(size=(n, 3))
    valid = rng.random(n) < 0.6
    A = vertex_adjacency(faces, n)
    fast = fill_unmatched(disp, valid, A, 7)
    slow = np.where(valid[:, None], disp, 0.0)
    neighbours = [set() for _ in range(n)]
    for a, b, c in faces:
        for i, j in ((a, b), (b, c), (c, a)):
            neighbours[i].add(j)
            neighbours[j].add(i)
    for _ in range(7):
        prev = slow.copy()
        for i in range(n):
            if not valid[i]:
                slow[i] = np.mean([prev[j] for j in neighbours[i]], axis=0)
    assert np.allclose(fast, slow, atol=1e-12)
    assert np.array_equal(fast[valid], disp[valid])
    end = np.zeros(n, bool)
    end[grid[:3].ravel()] = True  # the first three rows matched, shifted by (1, 0, 0)
    shift = np.where(end[:, None], [1.0, 0.0, 0.0], 0.0)
    filled = fill_unmatched(shift, end, A, 10)[:, 0].reshape(n_x, n_y).mean(1)
    assert filled[3] > 0.6 and np.all(np.diff(filled[3:]) < 0) and filled[-1] >= 0
    assert np.array_equal(fill_unmatched(shift, end, A, 0), shift)
    assert not fill_unmatched(disp, np.zeros(n, bool), A, 10).any()

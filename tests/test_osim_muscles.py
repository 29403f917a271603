"""OpenSim models with muscles as templates (skelmorph.musculoskeletal.osim_template): the
real gait2392 and Rajagopal 2016 read, written back unchanged, carried by the identity and by
a known deformation, re-derived and checked in OpenSim, and ``skelmorph personalise
gait2392`` on a real subject.

The models come from a local copy of ``opensim-org/opensim-models``
(:func:`skelmorph.datasets.opensim_model`: ``$SKELMORPH_OPENSIM_MODELS`` or
``~/.cache/skelmorph/opensim-models``), never from the repository. Where there is none (CI
machines have no network) these tests **skip**; ``SKELMORPH_REQUIRE_OPENSIM_MODELS=1`` makes
a missing copy a failure instead (not ``SKELMORPH_REQUIRE_SHARED``: ../shared does not hold
them)."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import opensim_model_or_skip

pytest.importorskip("opensim")

RIGHT_LEG = ["pelvis", "l_pelvis", "femur_r", "tibia_r", "fibula", "talus_r", "calcn_r"]


@pytest.fixture(scope="module")
def gait2392():
    from skelmorph.musculoskeletal.osim_template import read_osim_msk

    return read_osim_msk(opensim_model_or_skip("gait2392"))


@pytest.fixture(scope="module")
def rajagopal():
    from skelmorph.musculoskeletal.osim_template import read_osim_msk

    return read_osim_msk(opensim_model_or_skip("rajagopal2016"))


def _poses(n=12, seed=0):
    names = ["hip_flexion_r", "hip_adduction_r", "knee_angle_r", "ankle_angle_r"]
    rng = np.random.default_rng(seed)
    return names, rng.uniform([-0.5, -0.3, -1.8, -0.4], [1.2, 0.2, 0.0, 0.3], (n, 4))


def _identity_bones(src, bones):
    t = src.template
    return {b: (t.rest[t.bone_vertices(b)], t.rest[t.bone_vertices(b)], t.bone_mesh(b)[1])
            for b in bones}


def _parse(path):
    import xml.etree.ElementTree as ET

    return ET.parse(path).getroot()


def _numbers(root, tags):
    return {(e.tag, i): np.array([float(x) for x in e.text.split()])
            for i, e in enumerate(root.iter()) if e.tag in tags and e.text and e.text.strip()}


def test_a_torus_scales_its_radii_by_its_in_plane_stretch():
    from skelmorph.musculoskeletal.carry import scaled_size

    size = scaled_size("torus", np.array([10.0, 3.0, 0.0]), np.array([1.1, 1.3, 2.0]))
    assert np.allclose(size, [12.0, 3.6, 0.0])  # the mean of x and y's stretch, 1.2


# ------------------------------------------------------------------ reading, round trip
def test_gait2392_is_read_with_its_conditional_and_moving_points(gait2392):
    from collections import Counter

    kinds = Counter(kind for kind, _ in gait2392.refs)
    assert kinds["point"] == 288 + 26  # PathPoint + ConditionalPathPoint
    assert kinds["joint"] == 12
    assert len({id(e) for e, *_ in gait2392.moving}) == 8  # MovingPathPoints
    # rect_fem_r-P3: x and y splines on 17 knots, z on 2 (-2.0944 and 0.1745, beside x's
    # 0.174533): all three re-fitted on the union's 18
    knots = [k for e, _, _, _, k in gait2392.moving if e.get("name") == "rect_fem_r-P3"]
    assert [len(k) for k in knots] == [18, 18, 18]
    assert gait2392.model.bodies["femur_r"].mass == pytest.approx(9.3014)
    # a knot on the default pose is where OpenSim puts the moving point
    i = next(idx for e, c, _, idx, k in gait2392.moving
             if e.get("name") == "rect_fem_r-P3" and c == 0)
    k0 = list(knots[0]).index(0.0)
    import opensim

    m = opensim.Model(str(gait2392.path))
    s = m.initSystem()
    pp = m.getMuscles().get("rect_fem_r").getGeometryPath().getPathPointSet().get("rect_fem_r-P3")
    assert np.allclose(1000 * np.array(pp.getLocationInGround(s).to_numpy()),
                       gait2392.model.attachments[i[k0]].frame[:3, 3], atol=1e-6)


def test_round_trip_writes_the_same_model(gait2392, tmp_path):
    """Read -> write unchanged -> the same numbers, and OpenSim's muscle lengths equal."""
    from skelmorph.musculoskeletal.osim_template import (
        muscle_lengths,
        read_osim_msk,
        write_osim_msk,
    )

    out = write_osim_msk(gait2392, tmp_path / "same.osim")
    tags = {"location", "translation", "orientation", "mass", "mass_center", "inertia",
            "optimal_fiber_length", "tendon_slack_length", "x", "y", "range"}
    a, b = _numbers(_parse(gait2392.path), tags), _numbers(_parse(out), tags)
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    names, Q = _poses()
    f0, L0, p0 = muscle_lengths(gait2392.path, names, Q)
    f1, L1, p1 = muscle_lengths(out, names, Q)
    assert f0 == f1 and len(f0) == 92
    assert np.abs(L1 - L0).max() < 1e-9
    again = read_osim_msk(out)  # its meshes found in same_Geometry/
    assert again.template.n_vertices == gait2392.template.n_vertices
    assert np.abs(again.template.rest - gait2392.template.rest).max() < 1e-9


def test_identity_registration_leaves_everything_unchanged(gait2392, tmp_path):
    """With the template's joints carried (``joint_centres="carried"``)."""
    from skelmorph.musculoskeletal.personalise import carry_registered_osim

    t = gait2392.template.select_bones(RIGHT_LEG)
    res = carry_registered_osim(t, gait2392, t.rest.copy(), align=False, poses=80,
                                joint_centres="carried")
    out = res.save(tmp_path / "ident.osim")
    tags = {"location", "translation", "orientation", "mass", "mass_center", "inertia",
            "optimal_fiber_length", "tendon_slack_length"}
    a, b = _numbers(_parse(gait2392.path), tags), _numbers(_parse(out), tags)
    assert a.keys() == b.keys()
    worst = max((np.abs(a[k] - b[k]).max(), k) for k in a)
    assert worst[0] < 1e-9, worst
    for v in res.muscles.values():
        if "L0_template_mm" in v:
            assert abs(v["L0_subject_mm"] - v["L0_template_mm"]) < 1e-6
            assert abs(v["LT_subject_mm"] - v["LT_template_mm"]) < 1e-6
    assert res.check["conditional_points_moved"] == {}
    for c in res.check["coordinates"]:  # the same lengths over every sweep
        assert np.abs(res.check["sweeps"][c]["lengths_mm"]
                      - res.check["template_sweeps"][c]["lengths_mm"]).max() < 1e-6


def _inside(root, joints: set[str]) -> set[int]:
    """Indices (in ``root.iter()`` order) of the elements inside the named joints."""
    inner = {id(e) for j in root.iter() if j.get("name") in joints and j.tag.endswith("Joint")
             for e in j.iter()}
    return {i for i, e in enumerate(root.iter()) if id(e) in inner}


def _moving(root) -> set[int]:
    inner = {id(e) for m in root.iter("MovingPathPoint") for e in m.iter()}
    return {i for i, e in enumerate(root.iter()) if id(e) in inner}


def _opensim_joint_frames(path, joint: str, coordinate: str, q: float = 0.3):
    """OpenSim at ``path``: the joint's child frame origin (mm) at the default pose in the
    joint's parent *body* frame, and the rotation vector, in that frame, of the child body's
    rotation from the default to ``coordinate = q``."""
    import opensim

    from skelmorph.geometry.rotations import matrix_to_rotvec

    m = opensim.Model(str(path))
    s = m.initSystem()
    jt = m.getJointSet().get(joint)
    parent, child = jt.getParentFrame().findBaseFrame(), jt.getChildFrame().findBaseFrame()

    def pose(frame):
        T = frame.getTransformInGround(s)
        R, p = T.R(), T.p()
        M = np.eye(4)
        M[:3, :3] = [[R.get(i, k) for k in range(3)] for i in range(3)]
        M[:3, 3] = [1000.0 * p.get(i) for i in range(3)]
        return M

    Tp, Tc0 = pose(parent), pose(child)
    p = np.linalg.inv(Tp) @ np.r_[1000.0 * np.array(
        jt.getChildFrame().getPositionInGround(s).to_numpy()), 1.0]
    m.getCoordinateSet().get(coordinate).setValue(s, q)
    Tc1 = pose(child)
    return p[:3], matrix_to_rotvec(Tp[:3, :3].T @ Tc1[:3, :3] @ Tc0[:3, :3].T @ Tp[:3, :3])


def _in_parent(model, joint: str, g):
    """A geometric joint's centre and axis in its joint parent body's frame (mm)."""
    parent = {"knee_r": "femur_r", "ankle_r": "tibia_r"}[joint]
    F = model.bodies[parent].frame
    return (np.linalg.inv(F) @ np.r_[g.centre, 1.0])[:3], F[:3, :3].T @ g.axis


def test_identity_with_geometric_joints_changes_only_what_the_definition_implies(
        gait2392, tmp_path):
    """gait2392 onto itself with ``joint_centres="geometry"`` (the default): the knee and
    ankle are moved to the cylinders of gait2392's own condyles and talar trochlea. Asserted:
    in OpenSim the knee's and ankle's child frames sit at the fitted centres in the parent
    body's frame (0.01 mm: the knee's spline evaluated by OpenSim, 2 um) and the child body
    turns about the fitted axis as its coordinate moves (1e-6), the same way round as the
    template's;
    every other number of the XML is unchanged (1e-9: locations, masses, inertias, the
    other joints' frames, the knee's translation splines), except the moving points'
    splines (their knots re-expressed in the tibia through the moved knee); the muscle
    lengths at the default pose are the template's (1e-6 mm: the bodies did not move; those
    across the knee 1e-3 mm, measured 4e-5: the 2 um spline difference turned with the
    knee's frame); the
    muscles whose lengths depend on neither knee nor ankle keep their fibre and tendon
    lengths (1e-6 mm)."""
    from skelmorph.musculoskeletal.osim_template import (
        flexion_axis_world,
        muscle_lengths,
        read_osim_msk,
    )
    from skelmorph.musculoskeletal.personalise import carry_registered_osim

    t = gait2392.template.select_bones(RIGHT_LEG)
    res = carry_registered_osim(t, gait2392, t.rest.copy(), align=False, poses=80)
    geo = res.check["geometric_joints"]
    assert set(geo) == {"knee", "ankle"}
    out = res.save(tmp_path / "geo.osim")
    again = read_osim_msk(out)
    anchors = {a.name: a.frame[:3, 3] for a in gait2392.model.attachments if a.kind == "joint"}
    moved = {}
    for label, joint, coord in (("knee", "knee_r", "knee_angle_r"),
                                ("ankle", "ankle_r", "ankle_angle_r")):
        g = geo[label]
        c, axis = _in_parent(res.subject_model, joint, g)
        p, rv = _opensim_joint_frames(out, joint, coord)
        _, rv0 = _opensim_joint_frames(gait2392.path, joint, coord)
        # OpenSim's SimmSpline and skelmorph's spline give the knee's translation at 0 rad
        # 2 um apart: the tibia, and the talus below it, sit that far from skelmorph's
        assert np.linalg.norm(p - c) < 0.01, label
        assert np.linalg.norm(np.cross(rv / np.linalg.norm(rv), axis)) < 1e-6, label
        assert rv @ rv0 > 0, label  # flexion keeps its sign
        assert abs(np.linalg.norm(rv) - 0.3) < 1e-9
        ax = flexion_axis_world(again, joint, coord)
        assert abs(abs(ax @ g.axis) - 1.0) < 1e-9
        moved[label] = (np.linalg.norm(g.centre - anchors[joint]),
                        np.degrees(np.arccos(min(1.0, abs(g.axis @ flexion_axis_world(
                            gait2392, joint, coord))))))
    assert moved["knee"][0] < 15.0 and moved["knee"][1] < 6.0, moved
    r0, r1 = _parse(gait2392.path), _parse(out)
    tags = {"location", "translation", "orientation", "mass", "mass_center", "inertia", "x",
            "y", "range", "max_isometric_force", "pennation_angle_at_optimal"}
    a, b = _numbers(r0, tags), _numbers(r1, tags)
    assert a.keys() == b.keys()
    free = _inside(r0, {"knee_r", "ankle_r"}) | _moving(r0)
    changed = {k for k in a if a[k].shape != b[k].shape or np.abs(a[k] - b[k]).max() > 1e-9}
    assert changed and changed <= {k for k in a if k[1] in free}, changed - {
        k for k in a if k[1] in free}
    assert {k[0] for k in changed if k[1] in _inside(r0, {"knee_r", "ankle_r"})} == {
        "translation", "orientation"}
    f0, L0, _ = muscle_lengths(gait2392.path, [], np.zeros((1, 0)))
    f1, L1, _ = muscle_lengths(out, [], np.zeros((1, 0)))
    sw = res.check["template_sweeps"]
    names = res.check["muscles"]
    assert f0 == names
    knee = np.ptp(sw["knee_angle_r"]["lengths_mm"], axis=0) > 1e-9  # across the knee
    assert 10 <= knee.sum() <= 20
    assert f0 == f1 and np.abs(L1 - L0)[:, ~knee].max() < 1e-6
    assert np.abs(L1 - L0)[:, knee].max() < 1e-3  # measured 4e-5 mm
    still = [n for k, n in enumerate(names)
             if np.ptp(sw["knee_angle_r"]["lengths_mm"][:, k]) < 1e-9
             and np.ptp(sw["ankle_angle_r"]["lengths_mm"][:, k]) < 1e-9]
    assert len(still) >= 60  # the hip's, the left leg's, the back's
    for n in still:
        v = res.muscles[n]
        assert abs(v["L0_subject_mm"] - v["L0_template_mm"]) < 1e-6, n
        assert abs(v["LT_subject_mm"] - v["LT_template_mm"]) < 1e-6, n
    assert res.check["finite"]


def test_rajagopal_wrap_cylinders_and_markers_round_trip(rajagopal, tmp_path):
    from collections import Counter

    from skelmorph.musculoskeletal.osim_template import (
        carry_osim,
        muscle_lengths,
        write_osim_msk,
    )

    geoms = Counter(a.geom_type for a in rajagopal.model.attachments if a.kind == "geom")
    assert geoms == {"cylinder": 40}
    assert sum(1 for k, e in rajagopal.refs if k == "point" and e.tag == "Marker") > 40
    bones = ["pelvis", "femur_r", "tibia_r", "r_fibula", "patella_r", "talus_r", "calcn_r"]
    ident = carry_osim(rajagopal, _identity_bones(rajagopal, bones))
    out = write_osim_msk(ident, tmp_path / "raj.osim")
    names, Q = _poses(6)
    f0, L0, _ = muscle_lengths(rajagopal.path, names, Q)
    f1, L1, _ = muscle_lengths(out, names, Q)
    assert f0 == f1 and np.abs(L1 - L0).max() < 1e-6


# ------------------------------------------------------------------ known deformation
def test_known_deformation_is_carried_within_half_a_millimetre(gait2392, tmp_path):
    """The right leg warped by a known smooth deformation and per-bone scaling: the written
    model's path points near their bone (<= 10 mm, read back from the XML in their body
    frames) and the leg's joint anchors <= 0.5 mm from the truth; the quadriceps' moving
    points, in the femur's frame at every knee angle (OpenSim), within 0.5 mm of the truth
    carried by the femur they ride on."""
    from skelmorph.musculoskeletal.osim_template import read_osim_msk
    from skelmorph.musculoskeletal.personalise import carry_registered_osim
    from skelmorph.musculoskeletal.synthetic import (
        carry_errors,
        known_deformation,
        osim_path_point_errors,
    )

    t = gait2392.template.select_bones(RIGHT_LEG)
    Y, truth = known_deformation(t, gait2392.model, seed=0)
    res = carry_registered_osim(t, gait2392, Y, align=False, poses=80, joint_centres="carried")
    err = carry_errors(t, gait2392.model, res.subject_model, truth)
    path = res.save(tmp_path / "syn.osim")
    again = read_osim_msk(path)
    # every named point and joint anchor as written, in its body frame -> the truth's world
    from scipy.spatial import cKDTree

    near = []
    for a0, a1, (kind, _) in zip(gait2392.model.attachments, again.model.attachments,
                                 gait2392.refs, strict=True):
        bones = [b for b in gait2392.model.bodies[a0.body].bones if b in t.bone_names]
        if not bones or kind not in ("point", "joint"):
            continue
        local = np.linalg.inv(again.model.bodies[a1.body].frame) @ a1.frame[:, 3]
        p = (res.subject_model.bodies[a1.body].frame @ local)[:3]
        X = np.concatenate([t.rest[t.bone_vertices(b)] for b in bones])
        if kind == "point" and cKDTree(X).query(a0.frame[:3, 3])[0] < 10.0:
            near.append(np.linalg.norm(p - truth.points(a0.body, a0.frame[:3, 3])[0]))
    assert len(near) > 100 and max(near) <= 0.5, max(near)
    assert max(err["site_near"]) <= 0.5
    # joint anchors (the first: the ground joint's, at the pelvis origin amid the pelvic
    # ring, far from the halves' vertices: measured 3.4 mm; not a pivot of the leg)
    assert len(err["joint_anchor"]) == 5 and max(err["joint_anchor"][1:]) <= 0.5
    # the quadriceps' moving points, in the femur frame over the knee's range
    d = osim_path_point_errors(
        gait2392.path, path, (gait2392.model.bodies["femur_r"].frame,
                              res.subject_model.bodies["femur_r"].frame), truth, "femur_r",
        {m: -1 for m in ("rect_fem_r", "vas_int_r", "vas_lat_r", "vas_med_r")},
        "knee_angle_r", np.linspace(-2.0, 0.1, 22))
    assert d.max() <= 0.5, d.max()


def test_continuous_lengths_over_a_knee_sweep(gait2392, tmp_path):
    """On a synthetic subject: OpenSim loads it, and no muscle length jumps over the knee's
    range -- refining the step 4 times shrinks each muscle's largest change between
    neighbouring angles at least 1.7 times (a smooth curve: 4 times; a jump: not at all)."""
    from skelmorph.musculoskeletal.osim_template import check_osim
    from skelmorph.musculoskeletal.personalise import carry_registered_osim
    from skelmorph.musculoskeletal.synthetic import known_deformation

    t = gait2392.template.select_bones(RIGHT_LEG)
    Y, _ = known_deformation(t, gait2392.model, seed=1)
    res = carry_registered_osim(t, gait2392, Y, align=False, poses=80, joint_centres="carried")
    path = res.save(tmp_path / "syn.osim")
    for p in (gait2392.path, path):
        coarse, fine = (check_osim(p, ["knee_angle_r"], steps=n, arm_every=10 ** 6)
                        ["sweeps"]["knee_angle_r"]["lengths_mm"] for n in (61, 241))
        assert np.all(np.isfinite(fine))
        dc = np.abs(np.diff(coarse, axis=0)).max(axis=0)
        df = np.abs(np.diff(fine, axis=0)).max(axis=0)
        crossing = dc > 0.05
        assert crossing.sum() >= 13
        assert np.all(df[crossing] <= dc[crossing] / 1.7), (df / dc)[crossing].max()
    # moment arms from OpenSim, finite, and the knee extensors' positive over the range
    chk = check_osim(path, ["knee_angle_r"], steps=21, arm_every=2)
    arms = chk["sweeps"]["knee_angle_r"]["moment_arms_mm"]
    assert np.all(np.isfinite(arms))
    vi = chk["muscles"].index("vas_int_r")
    assert np.all(arms[:, vi] > 5.0)


# ------------------------------------------------------------------ real subject, CLI
def test_personalise_gait2392_cli_on_a_real_subject(gait2392, lowerlimb, tmp_path, capsys):
    import opensim
    from helpers import fast_personalise_config

    from skelmorph import datasets
    from skelmorph.cli import main
    from skelmorph.formats import save_mesh

    auto = datasets.lowerlimb("LHDL_CT", lowerlimb)
    auto = auto.select_bones([b for b in auto.bone_names if b != "patella_r"])  # none in 2392
    bones = tmp_path / "bones.stl"
    save_mesh(bones, auto.rest, auto.faces)
    cfg = fast_personalise_config(tmp_path)
    out = tmp_path / "subject.osim"
    rc = main(["personalise", str(gait2392.path), str(bones), "-o", str(out), "--config",
               str(cfg), "--bones", ",".join(RIGHT_LEG), "--poses", "100", "-q"])
    text = capsys.readouterr().out
    # the exit code is the verdict's (3: a bone failed; the model is written either way):
    # this short schedule leaves the fibula, which LHDL_CT's tibia mesh holds as a second
    # component, 1.8-1.9 mm off, at the edge of `failed` (2026-12-22: `suspect` before the
    # overlap start, `failed` after it, 26 % of it on the tibia)
    assert rc == (3 if "verdict: failed" in text else 0), text
    assert "verdict: " in text and "OpenSim: loads, initSystem" in text and "finite" in text
    m = opensim.Model(str(out))
    s = m.initSystem()
    assert m.getMuscles().getSize() == 92
    assert (out.parent / "subject_Geometry" / "femur_r.vtp").is_file()
    for i in range(m.getMuscles().getSize()):
        mu = m.getMuscles().get(i)
        assert mu.getOptimalFiberLength() > 0 and mu.getTendonSlackLength() > 0
        assert np.isfinite(mu.getLength(s))


def test_geometric_knee_and_ankle_on_a_real_subject(gait2392, lowerlimb, tmp_path):
    """gait2392 registered onto LHDL_CT by the CLI test's short schedule, the knee and ankle
    from the subject's articular surfaces (the default): in OpenSim the written model
    initSystems, the knee's and ankle's child frames sit at the fitted cylinders' centres
    in their parent bodies (0.01 mm; OpenSim poses the bodies at the template's default
    pose, not as scanned) and the child turns about the fitted axis; the knee centre is nearer
    the experts' (``manual_LHDL_CT.osim``; measured 2026-12-22 with this schedule: 5.1 mm,
    the full schedule's 5.7 mm) than gait2392's own knee carried by the same registration
    (12.3 mm)."""
    import warnings

    from helpers import fast_personalise_config, load_subject

    from skelmorph import datasets
    from skelmorph.geometry.rigid import apply, invert
    from skelmorph.musculoskeletal.osim_template import carry_osim
    from skelmorph.musculoskeletal.personalise import personalise

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        subject = load_subject("LHDL_CT")
    auto = datasets.lowerlimb("LHDL_CT", lowerlimb)
    auto = auto.select_bones([b for b in auto.bone_names if b != "patella_r"])
    res = personalise(gait2392.path, (auto.rest, auto.faces), bones=RIGHT_LEG, poses=40,
                      config=str(fast_personalise_config(tmp_path)))
    geo = res.check["geometric_joints"]
    assert set(geo) == {"knee", "ankle"} and res.check["finite"]
    out = res.save(tmp_path / "subject.osim")
    for label, joint, coord in (("knee", "knee_r", "knee_angle_r"),
                                ("ankle", "ankle_r", "ankle_angle_r")):
        c, axis = _in_parent(res.subject_model, joint, geo[label])
        p, rv = _opensim_joint_frames(out, joint, coord)
        assert np.linalg.norm(p - c) < 0.01, label
        assert np.linalg.norm(np.cross(rv / np.linalg.norm(rv), axis)) < 1e-6, label
    back = invert(res.alignment)
    expert = subject.expert["knee_r_parent"].origin
    t, Y = res.registration.source, apply(res.alignment, res.registration.template.rest)
    carried = carry_osim(gait2392, {b: (t.rest[t.bone_vertices(b)], Y[t.bone_vertices(b)],
                                        t.bone_mesh(b)[1]) for b in t.bone_names})
    anchor = {a.name: a.frame[:3, 3] for a in carried.model.attachments if a.kind == "joint"}
    err = np.linalg.norm(apply(back, geo["knee"].centre[None])[0] - expert)
    err_carried = np.linalg.norm(apply(back, anchor["knee_r"][None])[0] - expert)
    assert err <= 8.0 and err < err_carried - 3.0, (err, err_carried)


def test_an_osim_template_is_written_as_osim_only(tmp_path, capsys):
    from skelmorph.cli import main

    path = opensim_model_or_skip("gait2392")
    assert main(["personalise", str(path), "nope.stl", "-o", str(tmp_path / "s.xml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("skelmorph: error:") and ".osim" in err[0]


# ------------------------------------------------------------------ constraints, wraps
RAJAGOPAL_LEG = ["pelvis", "femur_r", "tibia_r", "r_fibula", "patella_r", "talus_r", "calcn_r"]


def test_coupled_poses_equal_opensims_assembled_ones(rajagopal):
    """Rajagopal's patella angle set from its coupler (the fast path) gives the lengths
    OpenSim's assembly gives (the slow, obviously right one) at random poses."""
    from skelmorph.musculoskeletal.osim_template import (
        coordinate_couplers,
        load_opensim,
        set_pose,
        template_poses,
    )

    osim, model, state = load_opensim(rajagopal.path)
    couplers = coordinate_couplers(osim, model)
    assert sorted(d.getName() for d, *_ in couplers) == ["knee_angle_l_beta",
                                                          "knee_angle_r_beta"]
    names, Q = template_poses(rajagopal.path, 15, seed=4)  # in the coordinates' ranges
    cs, ms = model.getCoordinateSet(), model.getMuscles()
    coords = [cs.get(n) for n in names]
    muscles = [ms.get(i) for i in range(ms.getSize())]
    beta, knee = cs.get("knee_angle_r_beta"), cs.get("knee_angle_r")
    L = {}
    for mode in ("assembled", "coupled"):
        rows = []
        for row in Q:
            set_pose(model, state, coords, row, None if mode == "assembled" else couplers)
            assert beta.getValue(state) == pytest.approx(knee.getValue(state), abs=1e-6)
            rows.append([1000.0 * m.getLength(state) for m in muscles])
        L[mode] = np.array(rows)
    assert np.ptp(L["coupled"][:, [m.getName() for m in muscles].index("recfem_r")]) > 10
    assert np.abs(L["coupled"] - L["assembled"]).max() < 1e-3


def test_a_wrap_its_points_enter_is_refit_to_keep_them_outside(rajagopal, tmp_path):
    """The identity carry with the iliacus's pelvic wrap grown 25 %: the check finds the
    iliacus's femoral points inside it at hip angles where the template keeps them outside,
    :func:`fit_wraps` re-fits that wrap alone (the others keep their clearance) and then no
    sweep puts a point inside it."""
    from skelmorph.musculoskeletal.osim_template import (
        CLEARANCE_CAP,
        CLEARANCE_KEPT,
        carry_osim,
        check_osim,
        fit_wraps,
        points_entering_wraps,
        wrap_clearance,
        wrap_points,
        write_osim_msk,
    )

    sub = carry_osim(rajagopal, _identity_bones(rajagopal, RAJAGOPAL_LEG))
    k = next(i for i, a in enumerate(sub.model.attachments)
             if a.kind == "geom" and a.name == "IL_at_brim_r")
    sub.model.attachments[k].size[0] *= 1.25
    el = sub.refs[k][1]
    el.find("radius").text = repr(float(el.find("radius").text) * 1.25)
    coords = ["hip_flexion_r", "hip_adduction_r", "hip_rotation_r"]
    ref = check_osim(rajagopal.path, coords, steps=31, arm_every=10 ** 6)
    grown = write_osim_msk(sub, tmp_path / "grown.osim")
    before = points_entering_wraps(check_osim(grown, coords, steps=31, arm_every=10 ** 6), ref)
    assert {r["wrap"] for r in before} == {"IL_at_brim_r"}
    fit = fit_wraps(sub, rajagopal.path, grown, poses=100, seed=1)
    assert set(fit) == {"IL_at_brim_r"} and fit["IL_at_brim_r"]["margin_before_mm"] < -1.0
    assert fit["IL_at_brim_r"]["margin_after_mm"] > -1e-6
    refit = write_osim_msk(sub, tmp_path / "refit.osim")
    assert points_entering_wraps(check_osim(refit, coords, steps=31, arm_every=10 ** 6),
                                 ref) == []
    # the constraint as stated, recomputed from OpenSim's points at the fit's poses
    from skelmorph.musculoskeletal.osim_template import template_poses

    names, Q = template_poses(rajagopal.path, 100, 1)
    (kT, PT), (kS, PS) = (wrap_points(p, names, Q) for p in (rajagopal.path, refit))
    idx = [i for i, key in enumerate(kS) if key[0] == "IL_at_brim_r"]
    cT = wrap_clearance("cylinder", kT[idx[0]][5], PT[:, idx])
    cS = wrap_clearance("cylinder", kS[idx[0]][5], PS[:, idx])
    r = 1.25 * kT[idx[0]][5][0]  # the carried (grown) radius the fit starts from
    assert kS[idx[0]][5][0] < r
    ok = cT > 0
    assert np.all(cS[ok] >= CLEARANCE_KEPT * np.minimum(1.25 * cT[ok], CLEARANCE_CAP * r) - 1e-3)


def test_wrap_clearance_of_a_cylinder_sphere_and_ellipsoid():
    from skelmorph.musculoskeletal.osim_template import wrap_clearance

    p = np.array([[3.0, 4.0, 100.0], [0.0, 1.0, 0.0]])
    assert np.allclose(wrap_clearance("cylinder", np.array([2.0, 10.0]), p), [3.0, -1.0])
    assert np.allclose(wrap_clearance("sphere", np.array([2.0]), p[1:]), [-1.0])
    assert np.allclose(wrap_clearance("ellipsoid", np.array([1.0, 2.0, 4.0]),
                                      np.array([[0.0, 4.0, 0.0]])), [1.0])
    assert np.isnan(wrap_clearance("torus", np.array([1.0, 2.0]), p)).all()


def test_rajagopal_on_a_real_subject_keeps_its_muscles_outside_their_wraps(rajagopal,
                                                                          lowerlimb, tmp_path):
    """Rajagopal 2016 personalised onto LHDL_CT (the shortened schedule): the carried
    wraps let some of their muscles' points in over the sampled poses (the fit's margin
    before < 0), the re-fitted ones keep them out over every sweep, and the lengths do not
    jump over hip adduction (with the wraps as carried, the full schedule: 8.75 mm; the
    template's 0.05 mm)."""
    from helpers import fast_personalise_config

    from skelmorph import datasets
    from skelmorph.musculoskeletal.personalise import personalise

    auto = datasets.lowerlimb("LHDL_CT", lowerlimb)
    bones = ["pelvis", "l_pelvis", "femur_r", "tibia_r", "r_fibula", "patella_r", "talus_r",
             "calcn_r"]
    res = personalise("rajagopal2016", (auto.rest, auto.faces), bones=bones, poses=100,
                      config=fast_personalise_config(tmp_path))
    fitted = res.check["wraps_refit"]
    assert fitted and min(v["margin_before_mm"] for v in fitted.values()) < -1.0
    assert all(v["margin_after_mm"] > -1e-3 for v in fitted.values())
    assert res.check["points_entering_wraps"] == []
    assert res.check["finite"]
    assert res.check["max_jump_mm"]["hip_adduction_r"] < 1.0

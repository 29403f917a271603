"""Issue 17: a subject-specific musculoskeletal model (MyoLeg, OpenSim's) onto the subjects.

    python benchmarks/bench_personalise.py [--subjects LHDL_CT,...] [--seeds 3 | --seed-list 9,10]
        [--json F] [--pictures DIR] [--template myoleg|gait2392|rajagopal2016] [--slide-mm S]
        [--carry-only]

``--template gait2392`` / ``rajagopal2016`` (OpenSim's models with muscles, from a local
copy of opensim-models: :func:`skelmorph.datasets.opensim_model`) gives the same rows for
an OpenSim template (:func:`synthetic_osim`, :func:`real_osim`): the known truth includes
Rajagopal's wrap cylinders and gait2392's quadriceps' moving path points (OpenSim, in the
femur frame over the knee's range; the joints carried), the knee and ankle are the
geometric ones (the default) beside the template's carried, their axes as each model's XML
writes them (:func:`osim_axis_errors`), the moment arms are OpenSim's, and the personalised
model's OpenSim check (``initSystem``, the largest second difference of a muscle length
over each coordinate's sweep) is reported. ``--pictures DIR``: the first subject's moment
arms in ``DIR/personalise_moment_arms_<template>.png``; ``--seeds 0``: no known truth;
``--slide-mm S``: the known truth's vertices also slid along the surface (S mm rms), the
freedom a real registration leaves them
(:func:`skelmorph.musculoskeletal.synthetic.known_deformation`). ``--carry-only``: the known
truth of the carry alone (:func:`carry_only`: :func:`~skelmorph.musculoskeletal.carry.
carry_model`, no OpenSim, no wrap fit, no check; about a second a seed), no subjects.

(a) **Known truth** (``synthetic``): MyoLeg's bones warped by a known smooth deformation
    and per-bone anisotropic scaling (:mod:`skelmorph.musculoskeletal.synthetic`); what is
    carried (sites near / far from their bone, wrap and contact geom centres, their axes,
    radii, joint anchors) against the truth. Target: <= 0.5 mm. Per-bone scaling pulls a
    joint's two bones apart, so a pivot's truth is taken as the bone's that carries it (the
    one around it, else the nearer: the rule the carry follows).
(b) **Real subjects** (``real``): ``personalise("myoleg", subject bones)`` for each of the
    four subjects (knee and ankle pivots and axes from the subject's articular surfaces,
    :mod:`skelmorph.musculoskeletal.joint_geometry`; beside them, ``carried``: MyoLeg's
    own pivots carried with the same registration, ``joint_centres="carried"``)
    (STAPLE meshes of ``automatic_<subject>.osim``, merged; TLEM2_CT has no
    pelvis, so the pelvis halves are left out of its template): the per-bone fit; hip,
    knee and ankle centres (MyoLeg's ``hip_flexion_r``, ``knee_angle_r``,
    ``ankle_angle_r`` anchors, mapped back to the scanner frame) against the experts'
    frames (``manual_<subject>.osim``: ``hip_r_child``, ``knee_r_parent``,
    ``ankle_r_child``, mapped to the scanner frame as in ``benchmarks/lowerlimb.py``);
    moment arms of the right leg's muscles over hip flexion, knee and ankle angles,
    divided by the joint's size factor, against the template's -- and the same for a
    **linearly scaled model** (Scale-tool style: each body scaled by its bone length
    ratio, :func:`skelmorph.musculoskeletal.analysis.linearly_scaled_positions`); its
    joint centres (and the unscaled template's) are placed on the subject by the rigid fit
    of the bone that carries each (as inverse kinematics would pose the model).
    The subject model is also written as OpenSim (the right leg,
    :func:`skelmorph.musculoskeletal.opensim_model.mjcf_to_osim`) and its muscle lengths
    compared with MuJoCo's over 50 sampled poses.
(c) **Time** end to end per subject (registration + carry + muscles + check), on this
    busy 2-core machine.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from helpers import LOWERLIMB_DATA, load_subject  # noqa: E402

from skelmorph import datasets  # noqa: E402
from skelmorph.geometry.rigid import apply, invert, kabsch  # noqa: E402

JOINTS = {"hip": "hip_flexion_r", "knee": "knee_angle_r", "ankle": "ankle_angle_r"}
#: joints whose hinge axis is scored against the expert frame's z axis
AXIS_SCORED = ("knee", "ankle")
EXPERT = {"hip": "hip_r_child", "knee": "knee_r_parent", "ankle": "ankle_r_child"}
#: joint -> (MuJoCo joint, the bodies whose size factors normalise it); 12 angles over the
#: joint's range in the model
MOMENT_JOINTS = {"hip_flexion": ("hip_flexion_r", ("pelvis", "femur_r")),
                 "knee": ("knee_angle_r", ("femur_r", "tibia_r")),
                 "ankle": ("ankle_angle_r", ("tibia_r", "talus_r"))}
#: moment arms smaller than this (template, mm, at every angle) are not scored
MIN_MOMENT_ARM_MM = 5.0
GROUPS = {"hip_flexion": {"hip flexors": ("iliacus_r", "psoas_r", "recfem_r", "sart_r",
                                          "tfl_r"),
                          "hip extensors": ("glmax1_r", "glmax2_r", "glmax3_r", "bflh_r",
                                            "semimem_r", "semiten_r")},
          "knee": {"knee extensors": ("recfem_r", "vaslat_r", "vasmed_r", "vasint_r"),
                   "knee flexors": ("bflh_r", "bfsh_r", "semimem_r", "semiten_r",
                                    "gaslat_r", "gasmed_r")},
          "ankle": {"plantarflexors": ("soleus_r", "gaslat_r", "gasmed_r"),
                    "dorsiflexors": ("tibant_r", "edl_r", "ehl_r")}}


def synthetic(seeds=(0, 1, 2), slide_mm: float = 0.0) -> dict:
    """(a): errors of everything carried under a known deformation, per seed (``slide_mm``:
    the vertices also slid along the surface, :func:`known_deformation`)."""
    from skelmorph.musculoskeletal.mjcf_model import read_mjcf_model
    from skelmorph.musculoskeletal.personalise import carry_registered
    from skelmorph.musculoskeletal.synthetic import carry_errors, known_deformation

    t, spec = datasets.myoleg(), datasets.myoleg_spec()
    msk = read_mjcf_model(spec, {b: t.metadata["bone_body"][b] for b in t.bone_names})
    rows = []
    for seed in seeds:
        Y, truth = known_deformation(t, msk, seed=seed, slide_mm=slide_mm)
        out = carry_registered(t, spec, Y, align=False, poses=100, joint_centres="carried")
        err = carry_errors(t, msk, out.subject_model, truth)
        rows.append({"seed": seed, "finite": out.check["finite"],
                     **{k: {"n": len(v), "mean": float(np.mean(v)),
                            "p95": float(np.percentile(v, 95)), "max": float(np.max(v))}
                        for k, v in err.items()}})
    return {"rows": rows}


def _world_axes(m) -> dict[str, np.ndarray]:
    """Each joint's world axis at the reference pose."""
    import mujoco

    from skelmorph.musculoskeletal.mjcf_model import reference_qpos

    d = mujoco.MjData(m)
    d.qpos[:] = reference_qpos(m)
    mujoco.mj_kinematics(m, d)
    return {m.joint(j).name: np.array(d.xaxis[j]) for j in range(m.njnt)}


def _moment_scores(mT, mX, factors, names) -> dict:
    """Per joint and muscle group: RMS over angles and muscles of r_model / s - r_template
    (mm) for the scored muscles; the group's curves (template, model) for the pictures."""
    from skelmorph.musculoskeletal.analysis import moment_arms

    out = {}
    for label, (joint, bodies) in MOMENT_JOINTS.items():
        angles = np.linspace(*mT.jnt_range[mT.joint(joint).id], 12)
        s = float(np.mean([factors.get(b, 1.0) for b in bodies]))
        rT = moment_arms(mT, [joint], angles)[:, 0]
        rX = moment_arms(mX, [joint], angles)[:, 0] / s
        out[label] = {"size_factor": s,
                      "groups": _group_scores(GROUPS[label], rT, rX, names, angles)}
    return out


def _group_scores(groups_of: dict, rT, rX, names: list[str], angles) -> dict:
    """Per muscle group: RMS over angles and its scored muscles (template moment arms >=
    :data:`MIN_MOMENT_ARM_MM` at every angle) of ``rX - rT`` (A, M) mm, and its curves."""
    groups = {}
    for group, muscles in groups_of.items():
        idx = [names.index(m) for m in muscles if m in names]
        idx = [i for i in idx if np.abs(rT[:, i]).min() >= MIN_MOMENT_ARM_MM]
        if not idx:
            continue
        d = rX[:, idx] - rT[:, idx]
        groups[group] = {"muscles": [names[i] for i in idx],
                         "rms_mm": float(np.sqrt(np.mean(d ** 2))),
                         "rel": float(np.sqrt(np.mean(d ** 2)) / np.abs(rT[:, idx]).mean()),
                         "angles_deg": np.degrees(angles).tolist(),
                         "template": rT[:, idx].mean(axis=1).tolist(),
                         "model": rX[:, idx].mean(axis=1).tolist()}
    return groups


def _row(res, bones: list[str], errors: tuple[dict, dict, dict]) -> dict:
    """A subject row's registration and joint-centre entries."""
    v = res.registration.verdict
    return {"bones": bones, "verdict": v.status if v else None,
            "bone_fit_mm": {b.bone: b.to_target_mean for b in v.bones} if v else {},
            "joint_centre_error_mm": errors[0], "joint_centre_error_scaled_mm": errors[1],
            "joint_centre_error_template_rigid_mm": errors[2]}


def _subject(name: str):
    """A lower-limb subject's expert frames (``load_subject``) and STAPLE model."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return load_subject(name), datasets.lowerlimb(name, LOWERLIMB_DATA)


def centre_errors(res, subj, joints: dict, scaled_pos, scaled_model):
    """Hip, knee and ankle centres (the model's joint anchors ``joints``) against the
    experts' frames (mm): the personalised model's (mapped back to the scanner), and the
    linearly scaled model's and the template's, each placed on the subject by the rigid fit
    of the bone that carries it (as inverse kinematics would pose a scaled model onto the
    subject's bones). Also returns the vertices of that bone per joint."""
    from skelmorph.musculoskeletal.analysis import joint_centres
    from skelmorph.musculoskeletal.synthetic import pivot_body_of

    tmpl, reg = res.registration.source, res.registration.template.rest
    back = invert(res.alignment)  # template world -> scanner
    centres = joint_centres(res.subject_model, joints)
    expert = {k: subj.expert[v].origin for k, v in EXPERT.items() if v in subj.expert}
    err = {k: float(np.linalg.norm(apply(back, centres[k][None])[0] - expert[k]))
           for k in expert}
    sc = joint_centres(scaled_model, joints)
    tc = joint_centres(res.template_model, joints)
    err_scaled, err_template, vids = {}, {}, {}
    for k in expert:
        att = next(a for a in res.template_model.attachments
                   if a.kind == "joint" and a.name == joints[k])
        body = pivot_body_of(tmpl, res.template_model, att)
        vids[k] = np.concatenate([tmpl.bone_vertices(b) for b in tmpl.bone_names
                                  if tmpl.metadata["bone_body"][b] == body])
        for pos, c, out in ((scaled_pos, sc, err_scaled), (tmpl.rest, tc, err_template)):
            T = kabsch(pos[vids[k]], reg[vids[k]])
            out[k] = float(np.linalg.norm(apply(T, c[k][None])[0] - expert[k]))
    return err, err_scaled, err_template, vids


def real(subjects, verbose: bool = True) -> dict:
    """(b) and (c) on the real subjects."""
    from skelmorph.musculoskeletal.analysis import (
        bone_scale_factors,
        joint_centres,
        linearly_scaled_positions,
    )
    from skelmorph.musculoskeletal.personalise import carry_registered, personalise

    spec_T = datasets.myoleg_spec()
    from skelmorph.musculoskeletal.mjcf_model import compile_spec

    mT = compile_spec(spec_T)
    names = [mT.actuator(a).name for a in range(mT.nu)]
    rows = {}
    results = {}
    for name in subjects:
        subj, auto = _subject(name)
        template = datasets.myoleg()
        bones = list(template.bone_names)
        if "pelvis" not in subj.bones:
            bones = [b for b in bones if not b.endswith("_pelvis")]
        t0 = time.perf_counter()
        res = personalise("myoleg", (auto.rest, auto.faces), bones=bones)
        total = time.perf_counter() - t0
        tmpl = res.registration.source
        reg = res.registration.template.rest
        back = invert(res.alignment)  # template world -> scanner
        factors = bone_scale_factors(tmpl, reg, res.template_model)
        scaled_pos = linearly_scaled_positions(tmpl, res.template_model, factors)
        scaled = carry_registered(tmpl, spec_T, scaled_pos, align=False, poses=100,
                                  joint_centres="carried")  # Scale-tool style: its pivots
        err, err_scaled, err_template, vids = centre_errors(res, subj, JOINTS, scaled_pos,
                                                            scaled.subject_model)
        # MyoLeg's own pivots carried with the same registration (joint_centres="carried")
        carried = carry_registered(tmpl, spec_T, reg, poses=100, joint_centres="carried")
        cc = joint_centres(carried.subject_model, JOINTS)
        back_c = invert(carried.alignment)
        err_carried = {k: float(np.linalg.norm(apply(back_c, cc[k][None])[0]
                                               - subj.expert[EXPERT[k]].origin)) for k in err}
        axis_err = {"personalised": {}, "carried": {}, "linearly scaled": {}, "template": {}}
        axes_p = _world_axes(res.model)
        axes_c = _world_axes(carried.model)
        axes_t = _world_axes(mT)
        for k, vid in vids.items():
            if k in AXIS_SCORED:  # hinge axis vs the expert frame's z (sign-insensitive)
                ez = subj.expert[EXPERT[k]].matrix[:3, 2]
                T = kabsch(tmpl.rest[vid], reg[vid])  # scaled: the same rotation
                for label, ax in (("personalised", back[:3, :3] @ axes_p[JOINTS[k]]),
                                  ("carried", back_c[:3, :3] @ axes_c[JOINTS[k]]),
                                  ("template", T[:3, :3] @ axes_t[JOINTS[k]])):
                    axis_err[label][k] = float(np.degrees(np.arccos(min(1.0, abs(ax @ ez)))))
                axis_err["linearly scaled"][k] = axis_err["template"][k]
        # the same subject model in OpenSim: muscle lengths vs MuJoCo's over sampled poses
        import tempfile

        from skelmorph.musculoskeletal.mjcf_model import sample_poses
        from skelmorph.musculoskeletal.opensim_model import (
            compare_lengths,
            compare_moment_arms,
            mjcf_to_osim,
        )

        with tempfile.TemporaryDirectory() as tmp:
            osim_path = mjcf_to_osim(res.model, Path(tmp) / f"{name}.osim")
            opensim_cmp = compare_lengths(res.model, osim_path, sample_poses(res.model, 50, 1))
            opensim_arms = compare_moment_arms(res.model, osim_path,
                                               [j for j, _ in MOMENT_JOINTS.values()])
        ms = _moment_scores(mT, res.model, factors, names)
        ms_scaled = _moment_scores(mT, scaled.model, factors, names)
        ms_carried = _moment_scores(mT, carried.model, factors, names)
        rows[name] = {
            **_row(res, bones, (err, err_scaled, err_template)),
            "joint_centre_error_carried_mm": err_carried,
            "joint_axis_error_deg": axis_err,
            "size_factors": factors, "moment_arms": ms, "moment_arms_scaled": ms_scaled,
            "moment_arms_carried": ms_carried,
            "mujoco_check": {k: v_ for k, v_ in res.check.items() if k != "tendon_length_mm"},
            "muscles_scaled_instead": [k for k, x in res.muscles.items() if x["scaled_instead"]],
            "changed_most": res.changed_muscles(5),
            "time_s": total, "timings": res.timings,
            "opensim_lengths": {k: opensim_cmp[k] for k in ("within_1pct", "n",
                                                           "median_relative")},
            "opensim_moment_arms": opensim_arms,
            "opensim_worst": sorted(zip(opensim_cmp["muscles"], opensim_cmp["max_relative"],
                                        strict=True), key=lambda x: -x[1])[:8],
        }
        results[name] = (res, scaled)
        if verbose:
            print_subject(name, rows[name])
    return {"rows": rows, "_results": results}


# ------------------------------------------------------------------ OpenSim templates
#: joint label -> (coordinate, the bodies whose size factors normalise it)
OSIM_MOMENT = {"hip_flexion": ("hip_flexion_r", ("pelvis", "femur_r")),
               "knee": ("knee_angle_r", ("femur_r", "tibia_r")),
               "ankle": ("ankle_angle_r", ("tibia_r", "talus_r"))}
#: per OpenSim template: its right leg as registered onto the subjects (the subjects'
#: tibia meshes hold the fibula; gait2392 has no patella, so the subjects' is left out of
#: the target), its hip / knee / ankle joints, its muscle groups (Rajagopal's muscles are
#: named as MyoLeg's) and the muscles whose moving points ride on the femur
OSIM_TEMPLATES = {
    "gait2392": {
        "bones": ["pelvis", "l_pelvis", "femur_r", "tibia_r", "fibula", "talus_r", "calcn_r"],
        "joints": {"hip": "hip_r", "knee": "knee_r", "ankle": "ankle_r"},
        "drop_target": ("patella_r",),
        "groups": {"hip_flexion": {"hip flexors": ("iliacus_r", "psoas_r", "rect_fem_r",
                                                   "sar_r", "tfl_r"),
                                   "hip extensors": ("glut_max1_r", "glut_max2_r",
                                                     "glut_max3_r", "bifemlh_r", "semimem_r",
                                                     "semiten_r")},
                   "knee": {"knee extensors": ("rect_fem_r", "vas_lat_r", "vas_med_r",
                                               "vas_int_r"),
                            "knee flexors": ("bifemlh_r", "bifemsh_r", "semimem_r",
                                             "semiten_r", "lat_gas_r", "med_gas_r")},
                   "ankle": {"plantarflexors": ("soleus_r", "lat_gas_r", "med_gas_r"),
                             "dorsiflexors": ("tib_ant_r", "ext_dig_r", "ext_hal_r")}},
        "moving": ("rect_fem_r", "vas_int_r", "vas_lat_r", "vas_med_r")},
    "rajagopal2016": {
        "bones": ["pelvis", "l_pelvis", "femur_r", "tibia_r", "r_fibula", "patella_r",
                  "talus_r", "calcn_r"],
        "joints": {"hip": "hip_r", "knee": "walker_knee_r", "ankle": "ankle_r"},
        "drop_target": (), "groups": GROUPS, "moving": ()},
}


def synthetic_osim(seeds=(0, 1, 2), template: str = "gait2392", slide_mm: float = 0.0) -> dict:
    """(a) for an OpenSim template: the carried path points, wrap objects, joint anchors
    (not the ground joint's) and -- from OpenSim, in the femur frame over the knee's range
    -- gait2392's quadriceps' moving points against the known truth."""
    import tempfile

    from skelmorph.musculoskeletal.personalise import carry_registered_osim, load_msk_template
    from skelmorph.musculoskeletal.synthetic import (
        carry_errors,
        known_deformation,
        osim_path_point_errors,
    )

    spec = OSIM_TEMPLATES[template]
    t, src = load_msk_template(template)
    t = t.select_bones(spec["bones"])
    rows = []
    for seed in seeds:
        Y, truth = known_deformation(t, src.model, seed=seed, slide_mm=slide_mm)
        # the carry against the truth: the wrap fit off (the per-bone scaling pulls a joint's
        # bones apart, and the truth's own points enter its wraps: counted below)
        out = carry_registered_osim(t, src, Y, align=False, poses=100, refit_wraps=False,
                                    joint_centres="carried")
        # the moving points' knots (unnamed sites) are scored below, in the femur frame
        keep = [k for k, (kind, _) in enumerate(src.refs) if kind != "knot"]
        err = carry_errors(t, *(replace(m, attachments=[m.attachments[k] for k in keep])
                                for m in (src.model, out.subject_model)), truth)
        err["joint_anchor"] = err["joint_anchor"][1:]  # the ground joint's: no leg pivot
        with tempfile.TemporaryDirectory() as tmp:
            path = out.save(Path(tmp) / "syn.osim")
            if spec["moving"]:
                err["moving_point"] = osim_path_point_errors(
                    src.path, path, (src.model.bodies["femur_r"].frame,
                                     out.subject_model.bodies["femur_r"].frame), truth,
                    "femur_r", {m: -1 for m in spec["moving"]}, "knee_angle_r",
                    np.linspace(-2.0, 0.1, 22))
        rows.append({"seed": seed, "finite": out.check["finite"],
                     "points_entering_wraps": len(out.check["points_entering_wraps"]),
                     **{k: {"n": len(v), "mean": float(np.mean(v)),
                            "p95": float(np.percentile(v, 95)), "max": float(np.max(v))}
                        for k, v in err.items() if len(v)}})
    return {"rows": rows}


def carry_only(seeds=(0, 1, 2), template: str = "myoleg", slide_mm: float = 0.0) -> dict:
    """(a) for the carry alone: :func:`~skelmorph.musculoskeletal.carry.carry_model` of the
    template's model (an OpenSim template's moving points' knots left out) under the known
    deformation, against its truth (:func:`carry_errors`), per seed."""
    from skelmorph.musculoskeletal.carry import carry_model
    from skelmorph.musculoskeletal.synthetic import carry_errors, known_deformation

    if template in OSIM_TEMPLATES:
        from skelmorph.musculoskeletal.personalise import load_msk_template

        t, src = load_msk_template(template)
        t = t.select_bones(OSIM_TEMPLATES[template]["bones"])
        msk = src.model
        keep = [k for k, (kind, _) in enumerate(src.refs) if kind != "knot"]
    else:
        from skelmorph.musculoskeletal.mjcf_model import read_mjcf_model

        t, spec = datasets.myoleg(), datasets.myoleg_spec()
        msk = read_mjcf_model(spec, {b: t.metadata["bone_body"][b] for b in t.bone_names})
        keep = list(range(len(msk.attachments)))
    rows = []
    for seed in seeds:
        Y, truth = known_deformation(t, msk, seed=seed, slide_mm=slide_mm)
        bones = {b: (t.rest[t.bone_vertices(b)], Y[t.bone_vertices(b)], t.bone_mesh(b)[1])
                 for b in t.bone_names}
        carried = carry_model(msk, bones)
        err = carry_errors(t, *(replace(m, attachments=[m.attachments[k] for k in keep])
                                for m in (msk, carried)), truth)
        if template in OSIM_TEMPLATES:
            err["joint_anchor"] = err["joint_anchor"][1:]  # the ground joint's: no leg pivot
        rows.append({"seed": seed, **{k: {"n": len(v), "mean": float(np.mean(v)),
                                          "p95": float(np.percentile(v, 95)),
                                          "max": float(np.max(v))}
                                      for k, v in err.items() if len(v)}})
    return {"rows": rows}


def _osim_moment_scores(sweeps_T: dict, sweeps_X: dict, muscles: list[str],
                        factors: dict, groups: dict) -> dict:
    """:func:`_moment_scores` from OpenSim's moment arms (``check_osim`` sweeps)."""
    out = {}
    for label, (coord, bodies) in OSIM_MOMENT.items():
        s = float(np.mean([factors.get(b, 1.0) for b in bodies]))
        rT = sweeps_T[coord]["moment_arms_mm"]
        rX = sweeps_X[coord]["moment_arms_mm"] / s
        out[label] = {"size_factor": s,
                      "groups": _group_scores(groups[label], rT, rX, muscles,
                                              sweeps_T[coord]["arm_angles"])}
    return out


def osim_axis_errors(res, carried, source, subj, joints: dict, tmpl, reg) -> dict:
    """Knee and ankle flexion axes (:func:`~skelmorph.musculoskeletal.osim_template.
    flexion_axis_world`, as each model's XML writes its joint) against the experts' z
    (sign-insensitive, deg): the personalised (geometric) and carried models mapped back to
    the scanner, the template turned by the rigid fit of the joint's parent bones (the
    linearly scaled model: the same rotation)."""
    from skelmorph.musculoskeletal.osim_template import flexion_axis_world

    om = tmpl.metadata["opensim"]
    out = {"personalised": {}, "carried": {}, "linearly scaled": {}, "template": {}}
    for k in AXIS_SCORED:
        if EXPERT[k] not in subj.expert:
            continue
        ez = subj.expert[EXPERT[k]].matrix[:3, 2]
        jn, coord = joints[k], JOINTS[k]
        parent = om["joints"][jn]["parent_body"]
        vid = np.concatenate([tmpl.bone_vertices(b) for b in tmpl.bone_names
                              if tmpl.metadata["bone_body"][b] == parent])
        T = kabsch(tmpl.rest[vid], reg[vid])
        for label, R, m in (("personalised", invert(res.alignment)[:3, :3], res.subject),
                            ("carried", invert(carried.alignment)[:3, :3], carried.subject),
                            ("template", T[:3, :3], source)):
            ax = R @ flexion_axis_world(m, jn, coord)
            out[label][k] = float(np.degrees(np.arccos(min(1.0, abs(ax @ ez)))))
        out["linearly scaled"][k] = out["template"][k]
    return out


def real_osim(subjects, verbose: bool = True, template: str = "gait2392") -> dict:
    """(b) and (c) for an OpenSim template: ``personalise(template, ...)`` on each subject
    (STAPLE meshes; without the patella for gait2392, which lacks one; TLEM2_CT without the
    pelvis; knee and ankle from the subject's articular surfaces, the default), beside it
    the template's joints carried by the same registration (``joint_centres="carried"``):
    joint centres against the experts' and the knee and ankle axes against the experts' z,
    moment arms (OpenSim's, over hip flexion, knee and ankle) against the template's after
    size normalisation, and the linearly scaled model beside them."""
    from skelmorph.musculoskeletal.analysis import (
        bone_scale_factors,
        joint_centres,
        linearly_scaled_positions,
    )
    from skelmorph.musculoskeletal.personalise import (
        carry_registered_osim,
        load_msk_template,
        personalise,
    )

    spec = OSIM_TEMPLATES[template]
    _, source = load_msk_template(template)
    rows = {}
    for name in subjects:
        subj, auto = _subject(name)
        auto = auto.select_bones([b for b in auto.bone_names if b not in spec["drop_target"]])
        bones = list(spec["bones"])
        if "pelvis" not in subj.bones:
            bones = [b for b in bones if b not in ("pelvis", "l_pelvis")]
        t0 = time.perf_counter()
        res = personalise(template, (auto.rest, auto.faces), bones=bones)
        total = time.perf_counter() - t0
        tmpl, reg = res.registration.source, res.registration.template.rest
        factors = bone_scale_factors(tmpl, reg, res.template_model)
        scaled_pos = linearly_scaled_positions(tmpl, res.template_model, factors)
        scaled = carry_registered_osim(tmpl, source, scaled_pos, align=False, poses=100,
                                       joint_centres="carried")  # Scale-tool style
        err, err_scaled, err_template, _ = centre_errors(res, subj, spec["joints"],
                                                         scaled_pos, scaled.subject_model)
        # the template's own joints carried by the same registration
        carried = carry_registered_osim(tmpl, source, reg, poses=100, joint_centres="carried")
        cc = joint_centres(carried.subject_model, spec["joints"])
        back_c = invert(carried.alignment)
        err_carried = {k: float(np.linalg.norm(apply(back_c, cc[k][None])[0]
                                               - subj.expert[EXPERT[k]].origin)) for k in err}
        axis = osim_axis_errors(res, carried, source, subj, spec["joints"], tmpl, reg)
        geo = res.check.get("geometric_joints", {})
        # the geometric centre's offset from the experts' along their z (the hinge axis: where
        # "midway between the condyles" / "the middle of the trochlea" put it) and across it
        along = {}
        for k, g in geo.items():
            E = subj.expert[EXPERT[k]]
            d = apply(invert(res.alignment), g.centre[None])[0] - E.origin
            z = float(d @ E.matrix[:3, 2])
            along[k] = {"along_mm": z, "across_mm": float(np.sqrt(max(d @ d - z * z, 0.0)))}
        muscles = res.check["muscles"]
        ms = _osim_moment_scores(res.check["template_sweeps"], res.check["sweeps"], muscles,
                                 factors, spec["groups"])
        ms_scaled = _osim_moment_scores(res.check["template_sweeps"], scaled.check["sweeps"],
                                        muscles, factors, spec["groups"])
        ms_carried = _osim_moment_scores(res.check["template_sweeps"],
                                         carried.check["sweeps"], muscles, factors,
                                         spec["groups"])
        rows[name] = {
            **_row(res, bones, (err, err_scaled, err_template)),
            "joint_centre_error_carried_mm": err_carried,
            "joint_axis_error_deg": axis, "size_factors": factors,
            "geometric_fit": {k: {"radius_mm": g.fit.radius, "rms_mm": g.fit.rms,
                                  "points": len(g.points), **along[k]}
                              for k, g in geo.items()},
            "moment_arms": ms, "moment_arms_scaled": ms_scaled,
            "moment_arms_carried": ms_carried,
            "opensim_check": {"finite": res.check["finite"],
                              "max_jump_mm": res.check["max_jump_mm"],
                              "template_max_jump_mm": res.check["template_max_jump_mm"],
                              "carried_max_jump_mm": carried.check["max_jump_mm"],
                              "conditional_points_moved": len(
                                  res.check["conditional_points_moved"]),
                              "points_entering_wraps": res.check["points_entering_wraps"],
                              "wraps_refit": res.check["wraps_refit"]},
            "muscles_scaled_instead": [k for k, x in res.muscles.items()
                                       if x.get("scaled_instead")],
            "changed_most": res.changed_muscles(5), "time_s": total, "timings": res.timings,
        }
        if verbose:
            print_subject_osim(f"{template} onto {name}", rows[name])
    return {"rows": rows}


def _print_head(title: str, r: dict) -> None:
    print(f"\n{title}: verdict {r['verdict']}, {r['time_s']:.1f} s end to end "
          f"(registration {r['timings']['registration_s']:.1f} s)")
    print("  bone fit (mm): " + ", ".join(f"{b} {d:.2f}" for b, d in r["bone_fit_mm"].items()))
    for k in r["joint_centre_error_mm"]:
        carried = r.get("joint_centre_error_carried_mm", {})  # MJCF: geometric vs carried
        print(f"  {k:6s} centre vs expert: personalised"
              f"{' (geometric)' if carried else ''} {r['joint_centre_error_mm'][k]:6.1f} mm, "
              + (f"carried {carried[k]:6.1f} mm, " if carried else "")
              + f"linearly scaled {r['joint_centre_error_scaled_mm'][k]:6.1f} mm, template "
              f"(rigid) {r['joint_centre_error_template_rigid_mm'][k]:6.1f} mm")


def _print_arms(r: dict) -> None:
    for label, v in r["moment_arms"].items():
        for g, x in v["groups"].items():
            y = r["moment_arms_scaled"][label]["groups"].get(g)
            c = r.get("moment_arms_carried", {}).get(label, {}).get("groups", {}).get(g)
            print(f"  moment arms {label:11s} {g:15s}: personalised vs template "
                  f"{x['rms_mm']:5.1f} mm RMS ({100 * x['rel']:4.0f} %), "
                  + (f"carried pivots {c['rms_mm']:5.1f} mm, " if c else "")
                  + f"linearly scaled {y['rms_mm'] if y else float('nan'):5.1f} mm")


def _print_axes(r: dict) -> None:
    ax = r["joint_axis_error_deg"]
    print("  axis vs expert z (deg): " + ", ".join(
        f"{k} personalised {ax['personalised'][k]:.1f} / carried {ax['carried'][k]:.1f} / "
        f"template {ax['template'][k]:.1f}"
        for k in ax["personalised"]))


def print_subject_osim(title: str, r: dict) -> None:
    _print_head(title, r)
    _print_axes(r)
    for k, g in r["geometric_fit"].items():
        print(f"  {k} cylinder: radius {g['radius_mm']:.1f} mm, RMS {g['rms_mm']:.2f} mm, "
              f"{g['points']} points; centre vs expert {g['along_mm']:+.1f} mm along its z, "
              f"{g['across_mm']:.1f} mm across")
    _print_arms(r)
    c = r["opensim_check"]
    print(f"  OpenSim: initSystem, finite {c['finite']}; largest second difference of a "
          "length (mm), subject / template: " + ", ".join(
              f"{k} {c['max_jump_mm'][k]:.2f}/{c['template_max_jump_mm'][k]:.2f}"
              for k in c["max_jump_mm"])
          + "; carried joints: " + ", ".join(f"{k} {v:.2f}"
                                              for k, v in c["carried_max_jump_mm"].items())
          + f"; conditional ends moved {c['conditional_points_moved']}")
    w = c["wraps_refit"]
    print(f"  wraps re-fitted {len(w)}" + (
        f" (largest shift {max(v['shift_mm'] for v in w.values()):.1f} mm, smallest radius "
        f"scale {min(v['radius_scale'] for v in w.values()):.2f})" if w else "")
        + f"; points entering a wrap in the sweeps: {len(c['points_entering_wraps'])}")
    print(f"  muscles scaled instead of fitted: {len(r['muscles_scaled_instead'])}; changed "
          "most: " + ", ".join(f"{n} {100 * d:+.0f} %" for n, d, _ in r["changed_most"]))


def print_subject(name: str, r: dict) -> None:
    _print_head(name, r)
    _print_axes(r)
    _print_arms(r)
    print(f"  MuJoCo: finite {r['mujoco_check']['finite']}; muscles scaled instead of fitted: "
          f"{len(r['muscles_scaled_instead'])}")
    o = r["opensim_lengths"]
    print(f"  OpenSim (right leg): {o['within_1pct']} of {o['n']} muscle lengths within 1 % of "
          f"MuJoCo's over 50 poses (median difference {100 * o['median_relative']:.2g} %); "
          "worst: " + ", ".join(f"{n} {100 * w:.1f} %" for n, w in r["opensim_worst"][:4]))
    print("  OpenSim moment arms vs MuJoCo's: " + ", ".join(
        f"{j} max {v['max_abs_mm']:.2f} mm (median {100 * v['median_rel']:.2g} %)"
        for j, v in r["opensim_moment_arms"].items()))


def pictures(results: dict, folder: Path) -> list[Path]:
    """Muscles on the template and on one subject side by side; moment-arm curves."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import mujoco

    from skelmorph.musculoskeletal.mjcf_model import compile_spec, reference_qpos

    folder.mkdir(parents=True, exist_ok=True)
    from matplotlib.collections import PolyCollection

    name, (res, _) = next(iter(results.items()))
    mT = compile_spec(datasets.myoleg_spec())
    fig, axes = plt.subplots(1, 4, figsize=(14, 8))
    views = (("front", 0), ("side", 1))
    for k, (title, m) in enumerate((("MyoLeg template", mT), (f"personalised: {name}",
                                                              res.model))):
        d = mujoco.MjData(m)
        d.qpos[:] = reference_qpos(m)
        mujoco.mj_fwdPosition(m, d)
        right = [int(m.actuator_trnid[a, 0]) for a in range(m.nu)
                 if m.actuator(a).name.endswith("_r")]
        for v, (view, axis) in enumerate(views):
            ax = axes[2 * k + v]
            for g in range(m.ngeom):  # the right leg's bone meshes
                if m.geom_type[g] != int(mujoco.mjtGeom.mjGEOM_MESH):
                    continue
                body = m.body(m.geom_bodyid[g]).name
                if not (body.endswith("_r") or body == "pelvis"):
                    continue
                mid = m.geom_dataid[g]
                vert = m.mesh_vert[m.mesh_vertadr[mid]:m.mesh_vertadr[mid] + m.mesh_vertnum[mid]]
                face = m.mesh_face[m.mesh_faceadr[mid]:m.mesh_faceadr[mid] + m.mesh_facenum[mid]]
                w = (vert @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g]) * 1000
                ax.add_collection(PolyCollection(w[face][:, :, [axis, 2]], facecolor="0.85",
                                                 edgecolor="none", alpha=0.5))
            for i, t in enumerate(right):
                wx = d.wrap_xpos.reshape(-1, 3)  # (nwrap, 6): two points a row
                p = wx[d.ten_wrapadr[t]:d.ten_wrapadr[t] + d.ten_wrapnum[t]] * 1000
                p = p[np.abs(p).sum(axis=1) > 0]
                ax.plot(p[:, axis], p[:, 2], lw=0.9, color=plt.cm.tab20(i % 20))
            ax.set_title(f"{title} ({view})", fontsize=9)
            ax.set_aspect("equal")
            ax.autoscale_view()
            ax.set_xlabel(f"{'xy'[axis]} (mm)")
            ax.set_ylabel("z (mm)")
    fig.tight_layout()
    a = folder / "personalise_muscles.png"
    fig.savefig(a, dpi=110)
    plt.close(fig)
    return [a]


def moment_picture(row: dict, name: str, folder: Path, template: str = "MyoLeg",
                   filename: str = "personalise_moment_arms.png") -> Path:
    """Per muscle group, the mean moment arm over the joint's angle: the template's, the
    personalised model's and the linearly scaled model's (both divided by the size factor)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [(label, g) for label, v in row["moment_arms"].items() for g in v["groups"]]
    fig, axes = plt.subplots(2, (len(panels) + 1) // 2, figsize=(13, 6.5))
    for ax, (label, g) in zip(axes.ravel(), panels, strict=False):
        x = row["moment_arms"][label]["groups"][g]
        y = row["moment_arms_scaled"][label]["groups"].get(g)
        ax.plot(x["angles_deg"], x["template"], "k-", label="template")
        ax.plot(x["angles_deg"], x["model"], "r-", label="personalised / s")
        if y:
            ax.plot(y["angles_deg"], y["model"], "b--", label="linearly scaled / s")
        ax.set_title(f"{g} ({label})", fontsize=9)
        ax.set_xlabel("angle (deg)")
        ax.set_ylabel("mean moment arm (mm)")
    axes.ravel()[0].legend(fontsize=8)
    fig.suptitle(f"{template} onto {name}: moment arms divided by the joint's size factor s")
    fig.tight_layout()
    folder.mkdir(parents=True, exist_ok=True)
    out = folder / filename
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def _print_synthetic(rows: list[dict], prefix: str) -> None:
    for r in rows:
        print(f"{prefix}seed {r['seed']}: " + ", ".join(
            f"{k} mean {v['mean']:.3f} max {v['max']:.3f}" for k, v in r.items()
            if isinstance(v, dict)))


def run(subjects=("LHDL_CT", "ICL_MRI", "JIA_MRI", "TLEM2_CT"), seeds=(0, 1, 2),
        pictures_dir: Path | None = None, verbose: bool = True, slide_mm: float = 0.0) -> dict:
    out = {"synthetic": synthetic(seeds, slide_mm)}
    if verbose:
        _print_synthetic(out["synthetic"]["rows"], "")
    real_out = real(subjects, verbose)
    if pictures_dir is not None and real_out["_results"]:
        pictures(real_out["_results"], pictures_dir)
        first = next(iter(real_out["rows"]))
        moment_picture(real_out["rows"][first], first, pictures_dir)
    out["real"] = real_out["rows"]
    return out


def run_osim(subjects=("LHDL_CT", "ICL_MRI", "JIA_MRI", "TLEM2_CT"), seeds=(0, 1, 2),
             verbose: bool = True, template: str = "gait2392",
             pictures_dir: Path | None = None, slide_mm: float = 0.0) -> dict:
    """An OpenSim template's rows (a copy of opensim-models is needed: skelmorph.datasets);
    with ``pictures_dir``, the first subject's moment arms in
    ``personalise_moment_arms_<template>.png`` there. ``seeds=()``: no known-truth rows."""
    out = {"synthetic": synthetic_osim(seeds, template, slide_mm) if seeds else {"rows": []}}
    if verbose:
        _print_synthetic(out["synthetic"]["rows"], f"{template} ")
    out["real"] = real_osim(subjects, verbose, template)["rows"]
    if pictures_dir is not None and out["real"]:
        first = next(iter(out["real"]))
        moment_picture(out["real"][first], first, pictures_dir, template,
                       f"personalise_moment_arms_{template}.png")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subjects", default="LHDL_CT,ICL_MRI,JIA_MRI,TLEM2_CT")
    ap.add_argument("--seeds", type=int, default=3, help="known-truth seeds 0 .. N-1")
    ap.add_argument("--seed-list", help="known-truth seeds, e.g. 9,10,11 (instead of --seeds)")
    ap.add_argument("--slide-mm", type=float, default=0.0,
                    help="known truth: slide the vertices along the surface by this rms (mm), "
                         "as a real registration may")
    ap.add_argument("--template", choices=("myoleg", *OSIM_TEMPLATES), default="myoleg",
                    help="gait2392, rajagopal2016: OpenSim's models, from a local copy of "
                         "opensim-models (skelmorph.datasets.opensim_model)")
    ap.add_argument("--carry-only", action="store_true",
                    help="known truth of the carry alone (no OpenSim, no subjects)")
    ap.add_argument("--json")
    ap.add_argument("--pictures", help="folder for the pictures")
    args = ap.parse_args(argv)
    subjects = tuple(s for s in args.subjects.split(",") if s)
    seeds = (tuple(int(s) for s in args.seed_list.split(",")) if args.seed_list
             else tuple(range(args.seeds)))
    if args.carry_only:
        out = {"carry": carry_only(seeds, args.template, args.slide_mm)}
        _print_synthetic(out["carry"]["rows"], f"{args.template} carry ")
    elif args.template in OSIM_TEMPLATES:
        out = run_osim(subjects, seeds, template=args.template,
                       pictures_dir=Path(args.pictures) if args.pictures else None,
                       slide_mm=args.slide_mm)
    else:
        out = run(subjects, seeds,
                  Path(args.pictures) if args.pictures else None, slide_mm=args.slide_mm)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())

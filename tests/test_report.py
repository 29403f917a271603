"""Pictures: files are written, are real PNGs of a sensible size, and are not blank."""

from __future__ import annotations

import numpy as np
import pytest

from skelmorph.model import Frame, Template, TemplateError
from skelmorph.results.figures import (
    plot_convergence,
    render_error_map,
    render_registration,
    render_template,
    view_basis,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def small_hand() -> Template:
    """Five MyoHand finger bones (real meshes) with one frame each."""
    datasets = pytest.importorskip("skelmorph.datasets")
    try:
        hand = datasets.myohand()
    except TemplateError as exc:
        pytest.skip(str(exc))
    names = ["3mc_r", "3proxph_r", "3midph_r", "3distph_r", "capitate_r"]
    bones = [(n, *hand.bone_mesh(n)) for n in names]
    frames = []
    for n, v, _ in bones:
        T = np.eye(4)
        T[:3, 3] = v.mean(0)
        frames.append(Frame(f"{n}_centre", n, T))
    return Template.from_bones(bones, frames=frames, metadata={"name": "finger"})


def _check_png(path, min_bytes=8_000):
    from matplotlib.image import imread

    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC
    assert len(data) > min_bytes
    img = imread(path)
    h, w = img.shape[:2]
    assert 200 < h < 3000 and 200 < w < 5000
    rgb = img[..., :3]
    assert rgb.std() > 0.05  # not blank
    assert np.mean(rgb.mean(-1) < 0.95) > 0.01  # at least 1 % of the pixels drawn on
    return img


def test_render_template(tmp_path, small_hand):
    out = render_template(small_hand, tmp_path / "finger.png", title="a finger")
    assert out.exists()
    _check_png(out)
    # other positions, values as colours, one view in world axes
    values = np.linalg.norm(small_hand.rest - small_hand.rest.mean(0), axis=1)
    out2 = render_template(small_hand, tmp_path / "sub" / "values.png",
                           positions=small_hand.rest + 5.0, colors=values,
                           views=[(20, -60)], frames=False)
    _check_png(out2)
    with pytest.raises(TemplateError):
        render_template(small_hand, tmp_path / "bad.png", positions=np.zeros((3, 3)))
    with pytest.raises(TemplateError, match="view"):
        render_template(small_hand, tmp_path / "bad.png", views=["diagonal"])


def test_decimated_drawing_still_draws(tmp_path, small_hand):
    out = render_template(small_hand, tmp_path / "coarse.png", max_faces=2_000)
    _check_png(out)


def test_render_registration_and_error_map(tmp_path, small_hand):
    rng = np.random.default_rng(0)
    before = small_hand.rest + [10.0, -5.0, 3.0]
    after = small_hand.rest + rng.normal(scale=0.3, size=small_hand.rest.shape)
    err = np.linalg.norm(after - small_hand.rest, axis=1)
    out = render_registration(before, after, small_hand.faces, small_hand.rest,
                              small_hand.faces, err, tmp_path / "reg.png", title="finger",
                              max_faces=8_000)
    _check_png(out)
    out = render_error_map(after, small_hand.faces, err, tmp_path / "err.png",
                           vertex_bone=small_hand.vertex_bone, bone_names=small_hand.bone_names,
                           max_faces=8_000)
    _check_png(out)
    with pytest.raises(TemplateError, match="vertex_error_mm"):
        render_registration(before, after, small_hand.faces, small_hand.rest, small_hand.faces,
                            err[:10], tmp_path / "bad.png")


def test_plot_convergence(tmp_path):
    hist = [{"iteration": i, "level": i // 8, "mean_displacement": 5 * 0.7**i,
             "residual": 1 + 0.9**i, "correspondences_ms": 40.0 + i % 3,
             "deformation_ms": 8.0} for i in range(30)]
    _check_png(plot_convergence(hist, tmp_path / "conv.png"))
    # partial rows are fine
    _check_png(plot_convergence([{"residual": 1.0}, {"residual": 0.5}], tmp_path / "c2.png"),
               min_bytes=5_000)
    with pytest.raises(TemplateError, match="empty"):
        plot_convergence([], tmp_path / "c3.png")


def test_view_basis_is_a_rotation(small_hand):
    for view in ("front", "side", "top", (30, 45)):
        B = view_basis(small_hand.rest, view)
        assert np.allclose(B @ B.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(B) == pytest.approx(1.0)
    # 'front' puts the longest extent vertical
    p = small_hand.rest @ view_basis(small_hand.rest, "front").T
    ext = np.ptp(p, axis=0)
    assert ext[1] >= ext[0] and ext[1] >= ext[2]


@pytest.mark.parametrize("name,top,bottom", [
    ("automatic_LHDL_CT.osim", "pelvis", "calcn_r"),  # OpenSim: y up
    ("manual_ICL_MRI.osim", "pelvis", "calcn_r"),
])
def test_lower_limb_drawn_upright(lowerlimb, name, top, bottom):
    # the case: the foot was drawn at the top (density rule); now the model's up
    import warnings

    from skelmorph.formats import load
    from skelmorph.model import up_vector

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t = load(lowerlimb / name)
    np.testing.assert_array_equal(up_vector(t), [0.0, 1.0, 0.0])
    for view in ("front", "side"):
        B = view_basis(t.rest, view, up_vector(t))
        assert np.linalg.det(B) == pytest.approx(1.0)
        screen_up = {b: float(t.rest[t.bone_vertices(b)].mean(axis=0) @ B[1])
                     for b in (top, bottom)}
        assert screen_up[top] > screen_up[bottom] + 500.0  # mm: a whole leg apart


def test_mjcf_models_drawn_feet_down():
    # MuJoCo: z up; the dog stands on its paws, its skull above them
    from skelmorph import datasets
    from skelmorph.model import up_vector

    dog = datasets.dog()
    np.testing.assert_array_equal(up_vector(dog), [0.0, 0.0, 1.0])
    B = view_basis(dog.rest, "front", up_vector(dog))
    height = dog.rest @ B[1]
    paws = [b for b in dog.bone_names if b.startswith("Phalanx")]
    paw_height = np.mean([height[dog.bone_vertices(b)].mean() for b in paws])
    assert paw_height < np.percentile(height, 10)


def test_a_model_flat_along_its_up_keeps_its_long_axis_upright():
    """MyoHand lies horizontal in its MuJoCo world (z up): drawn with its world up it
    would be a thin strip, so its long axis stays the screen's up, fingers at the top."""
    from skelmorph import datasets
    from skelmorph.model import up_vector

    hand = datasets.decimate(datasets.myohand(), 2500)
    B = view_basis(hand.rest, "front", up_vector(hand))
    height = hand.rest @ B[1]
    assert np.ptp(height) > 0.9 * np.ptp(hand.rest @ np.linalg.svd(
        hand.rest - hand.rest.mean(axis=0), full_matrices=False)[2][0])
    finger = height[hand.bone_vertices("3distph_r")].mean()
    forearm = height[hand.bone_vertices("radius_r")].mean()
    assert finger > forearm

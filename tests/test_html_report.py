"""The HTML report of a registration folder: self-contained, and it draws in a real browser.

The browser test needs Debian's chromium (``apt-get install -y chromium``); it skips
without it.
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import pytest

from skelmorph import datasets
from skelmorph.cli.report import add_commands
from skelmorph.formats.meshes import save_mesh
from skelmorph.formats.native import save_native
from skelmorph.model import TemplateError
from skelmorph.results.html import report_data, write_report

BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


@pytest.fixture(scope="module")
def result_dir(tmp_path_factory) -> Path:
    """A real (short) registration of MyoHand onto a synthetic subject, as the CLI writes it,
    plus ``source/`` and ``target.ply``."""
    from skelmorph.registration import register
    from skelmorph.results.folder import write_registration
    from skelmorph.simulate import synthetic_subject

    t = datasets.decimate(datasets.myohand(), 2500)
    sub = synthetic_subject(t, seed=0, pose=np.zeros((len(t.joints), 3)), fuse=False,
                            noise_mm=0.05, scale_range=(0.95, 1.05))
    target = (sub.target_vertices, sub.target_faces)
    cfg = {"schedule": {"max_iterations": 6},
           "levels": [{"kind": "skeleton"}, {"kind": "bones"},
                      {"kind": "clusters", "cluster_size_relative": 0.4}]}
    result = register(t, target, cfg)
    out = tmp_path_factory.mktemp("reg") / "result"
    write_registration(result, target, out, truth=sub)
    save_native(t, out / "source")
    save_mesh(out / "target.ply", *target)
    return out


def test_report_is_one_self_contained_page(result_dir, tmp_path):
    page = write_report(result_dir, tmp_path / "report.html")
    text = page.read_text()
    # nothing is fetched: no external scripts, styles, images or fonts
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:|//)""", text)
    assert "<link" not in text and "@import" not in text and "url(" not in text
    assert text.count("data:image/png;base64,") == 2
    assert "<svg" in text and "<canvas" in text
    data = report_data(result_dir)
    names = {L["name"] for L in data["layers"]}
    assert names == {"result", "target", "template"}
    from skelmorph.formats.native import load_native

    model = load_native(result_dir / "model")
    for bone in model.bone_names:
        assert f"<td>{bone}</td>" in text
    for j in model.joints:
        assert f"<td>{j.name}</td>" in text
    assert len(data["frames"]) == len(model.joints)
    # the verdict of metrics.json is on the page, per bone
    verdict = data["metrics"]["verdict"]
    assert f"{verdict['status']} — match tolerance" in text
    for b in verdict["bones"]:
        assert f"<td>{b['bone']}</td><td>" in text and f"<td>{b['status']}</td>" in text
    # the colours are the distances to the target, consistent with metrics.json
    assert data["error"]["mean"] == pytest.approx(data["metrics"]["to_target_mean_mm"], rel=1e-6)


def test_report_without_target_or_source_and_cli(result_dir, tmp_path):
    bare = tmp_path / "bare"
    shutil.copytree(result_dir, bare)
    shutil.rmtree(bare / "source")
    (bare / "target.ply").unlink()
    data = report_data(bare)
    assert [L["name"] for L in data["layers"]] == ["result"]
    parser = argparse.ArgumentParser()
    add_commands(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["report", str(bare), "-o", str(tmp_path / "r.html")])
    assert args.func(args) == 0
    assert "no target.ply" in (tmp_path / "r.html").read_text()
    with pytest.raises(TemplateError, match="not a registration result"):
        write_report(tmp_path, tmp_path / "x.html")


def _browser() -> str | None:
    return next((shutil.which(b) for b in BROWSERS if shutil.which(b)), None)


def _chromium(browser: str, *args: str) -> subprocess.CompletedProcess:
    profile = tempfile.mkdtemp(prefix="skelmorph-chromium-")
    try:
        return subprocess.run(
            [browser, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
             "--no-first-run", "--disable-background-networking", "--disable-component-update",
             "--disable-sync", f"--user-data-dir={profile}", "--virtual-time-budget=20000",
             *args], capture_output=True, text=True, timeout=120)
    finally:
        shutil.rmtree(profile, ignore_errors=True)


def test_report_draws_in_headless_chromium(result_dir, tmp_path):
    browser = _browser()
    if browser is None:
        pytest.skip("no chromium: apt-get update && apt-get install -y chromium")
    page = write_report(result_dir, tmp_path / "report.html")
    dom = _chromium(browser, "--dump-dom", page.as_uri())
    assert dom.returncode == 0, dom.stderr[-2000:]
    body = re.search(r"<body[^>]*>", dom.stdout)
    assert body, dom.stdout[:500]
    assert "data-error" not in body.group(0), body.group(0)
    drawn = re.search(r'data-drawn="(\d+)"', body.group(0))
    assert drawn and int(drawn.group(1)) > 2000  # sampled pixels that are not background
    shot = tmp_path / "report.png"
    run = _chromium(browser, "--window-size=1100,900", f"--screenshot={shot}", page.as_uri())
    assert run.returncode == 0 and shot.is_file(), run.stderr[-2000:]
    import matplotlib.image as mpimg

    img = mpimg.imread(shot)[..., :3]
    assert (img.min(axis=2) < 0.9).mean() > 0.05  # a picture, not a blank page

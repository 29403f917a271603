"""Shared fixtures. Real-data tests read ``../shared/data`` beside the project.

They skip when it is absent, except under CI (``SKELMORPH_REQUIRE_SHARED=1``, set by
``.ci/run``), where a missing data folder is an error.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from helpers import SHARED


@pytest.fixture(scope="session", autouse=True)
def own_data_cache(tmp_path_factory):
    """A test run's data cache (:func:`skelmorph.fsutil.disk_cached`) is its own: nothing
    is read from, or left in, the user's cache (subprocesses inherit it)."""
    before = os.environ.get("SKELMORPH_CACHE")
    os.environ["SKELMORPH_CACHE"] = str(tmp_path_factory.mktemp("skelmorph-cache"))
    yield Path(os.environ["SKELMORPH_CACHE"])
    if before is None:
        os.environ.pop("SKELMORPH_CACHE", None)
    else:
        os.environ["SKELMORPH_CACHE"] = before


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Path of ``../shared/data``; skips (or fails under CI) when it is missing."""
    if not SHARED.is_dir():
        if os.environ.get("SKELMORPH_REQUIRE_SHARED") == "1":
            pytest.fail(f"real test data missing: {SHARED} (CI requires ../shared/data)")
        pytest.skip(f"real test data not found at {SHARED}")
    return SHARED


@pytest.fixture(scope="session")
def lowerlimb(shared_data: Path) -> Path:
    return shared_data / "lowerlimb"


@pytest.fixture(scope="session")
def fast_schedule() -> dict:
    """A short registration schedule for tests (same level kinds as the default)."""
    return {
        "initial": {"icp_iterations": 6},
        "schedule": {"max_iterations": 8, "tolerance": 0.05},
        "levels": [
            {"kind": "skeleton"},
            {"kind": "articulated"},
            {"kind": "proportions", "kappa": 4.0},
            {"kind": "articulated"},
            {"kind": "search"},
            {"kind": "articulated"},
            {"kind": "search"},
            {"kind": "proportions", "kappa": 4.0},
            {"kind": "proportions", "kappa": 4.0, "poses": "joints", "max_iterations": 16},
            {"kind": "proportions", "kappa": 4.0},
            {"kind": "clusters", "cluster_size_relative": 0.4},
        ],
    }


@pytest.fixture(scope="session")
def small_hand():
    """The real MyoHand decimated to 2.5k vertices."""
    from skelmorph import datasets

    return datasets.decimate(datasets.myohand(), 2500)


@pytest.fixture(scope="session")
def fused_subject(small_hand):
    """A synthetic subject of ``small_hand`` over its whole joint range (seed 4), fused at
    1 mm voxels to an 8k-vertex target: its truth is known exactly."""
    from skelmorph.simulate import synthetic_subject

    return synthetic_subject(small_hand, seed=4, pose="within", voxel_mm=1.0,
                             target_vertices=8000)


@pytest.fixture(scope="module")
def cluster():
    """A local Dask cluster of two single-threaded worker processes (skips without dask)."""
    distributed = pytest.importorskip("dask.distributed")
    c = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                 dashboard_address=":0")
    yield c
    c.close()

"""Cloud files: PLY and PCD written through open3d read back exactly, with headers other tools read."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from robot.cloud_io import read_cloud, require_open3d, to_open3d, write_cloud
from robot.errors import MissingDependencyError


def _cloud(n: int = 500, seed: int = 0) -> np.ndarray:
    """The project's (N, 6) cloud: float32 xyz (m) and rgb on the 8-bit grid, which files store exactly."""
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-1.0, 1.0, (n, 3)).astype(np.float32)
    rgb = (rng.integers(0, 256, (n, 3)) / 255.0).astype(np.float32)
    return np.concatenate([xyz, rgb], axis=1)


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_a_cloud_round_trips_through_its_file(tmp_path: Path, suffix: str) -> None:
    cloud = _cloud()
    path = write_cloud(tmp_path / f"c{suffix}", cloud)
    xyz, rgb = read_cloud(path)
    assert xyz.dtype == np.float32 and xyz.shape == (500, 3)
    np.testing.assert_array_equal(xyz, cloud[:, :3])  # float32 in, float32 (or double) stored: bit-exact
    assert rgb is not None
    np.testing.assert_allclose(rgb, cloud[:, 3:], atol=1e-6)
    # xyz alone: no colours come back
    write_cloud(tmp_path / f"xyz{suffix}", cloud[:, :3])
    xyz2, rgb2 = read_cloud(tmp_path / f"xyz{suffix}")
    np.testing.assert_array_equal(xyz2, cloud[:, :3])
    assert rgb2 is None


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_colours_off_the_8bit_grid_come_back_within_half_a_step(tmp_path: Path, suffix: str) -> None:
    rng = np.random.default_rng(1)
    xyz = rng.normal(size=(300, 3))
    rgb = rng.random((300, 3))
    write_cloud(tmp_path / f"c{suffix}", xyz, rgb)
    _, back = read_cloud(tmp_path / f"c{suffix}")
    assert back is not None
    np.testing.assert_allclose(back, rgb, atol=0.5 / 255 + 1e-6)
    assert np.abs(back - rgb).max() > 1e-4  # it really was quantised: the bound above is the one that holds


def test_the_headers_are_the_standard_binary_ones(tmp_path: Path) -> None:
    """What MeshLab / PCL read: the count and the fields in the plain-text header."""
    cloud = _cloud(123)
    ply = write_cloud(tmp_path / "c.ply", cloud).read_bytes()
    head = ply[: ply.index(b"end_header")].decode("ascii")
    assert head.startswith("ply\nformat binary_little_endian 1.0")
    assert "element vertex 123" in head
    assert all(f"property {t} {c}" in head for t, c in (("double", "x"), ("uchar", "red")))
    pcd = write_cloud(tmp_path / "c.pcd", cloud).read_bytes()
    head = pcd[: pcd.index(b"DATA")].decode("ascii")
    assert "POINTS 123" in head and "FIELDS x y z rgb" in head
    assert pcd[pcd.index(b"DATA") :].startswith(b"DATA binary")


def test_bad_paths_and_clouds_are_refused_before_writing(tmp_path: Path) -> None:
    cloud = _cloud(10)
    with pytest.raises(ValueError, match=r"\.ply or \.pcd"):
        write_cloud(tmp_path / "c.xyz", cloud)
    with pytest.raises(ValueError, match="no points"):
        write_cloud(tmp_path / "c.ply", cloud[:0])
    bad = cloud.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        write_cloud(tmp_path / "c.ply", bad)
    with pytest.raises(ValueError, match=r"\(N, 3\) xyz or \(N, 6\)"):
        write_cloud(tmp_path / "c.ply", cloud[:, :4])
    with pytest.raises(ValueError, match="not both"):
        write_cloud(tmp_path / "c.ply", cloud, cloud[:, 3:])
    assert not list(tmp_path.iterdir())
    with pytest.raises(FileNotFoundError):
        read_cloud(tmp_path / "missing.pcd")
    (tmp_path / "junk.ply").write_text("not a cloud")
    with pytest.raises(ValueError, match="read no points"):
        read_cloud(tmp_path / "junk.ply")


def test_to_open3d_carries_colours_and_normals() -> None:
    cloud = _cloud(50)
    normals = np.tile([0.0, 0.0, 1.0], (50, 1))
    pcd = to_open3d(cloud[:, :3], cloud[:, 3:], normals=normals)
    np.testing.assert_allclose(np.asarray(pcd.points), cloud[:, :3])
    np.testing.assert_allclose(np.asarray(pcd.colors), cloud[:, 3:])
    np.testing.assert_allclose(np.asarray(pcd.normals), normals)
    with pytest.raises(ValueError, match="normals must be"):
        to_open3d(cloud[:, :3], normals=normals[:10])


def test_a_missing_open3d_is_an_error_that_says_how_to_install_it(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "open3d", None)  # `import open3d` now raises ImportError
    with pytest.raises(MissingDependencyError, match="pip install open3d-cpu"):
        require_open3d()


def test_robot_imports_no_open3d_until_a_cloud_is_written() -> None:
    """open3d takes 1.7 s to import here: `import robot.cloud_io` (and the packages using it) must not."""
    import subprocess

    code = "import sys, robot.cloud_io, calibration.verify, fp3.perception; print('open3d' in sys.modules)"
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=root)
    assert out.stdout.strip() == "False"

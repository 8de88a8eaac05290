"""bench/gpu.py's logic on the CPU (``--device cpu``), so the one GPU run it gets does not die on a Python
error: its chunk rows for ``tiny`` with only the modules the GPU image has (mujoco, gym_hil, open3d, viser and
tyro made unimportable), and its FPS validity measure."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_fps_validity_is_one_for_exact_fps_and_flags_a_wrong_pick(monkeypatch):
    # bench/ on sys.path for this test only (restored after it, with what gpu.py adds itself): its modules'
    # names (calibration, sim, train, ...) would shadow the project's packages for every later import
    monkeypatch.syspath_prepend(str(ROOT / "bench"))
    from gpu import fps_validity

    from fp3.model.fps_kernel import fps_torch

    xyz = torch.rand(2, 300, 3, generator=torch.Generator().manual_seed(0))
    idx = fps_torch(xyz, 40)
    assert fps_validity(xyz, idx) == pytest.approx(1.0, abs=1e-12)
    bad = idx.clone()
    bad[1, 20] = bad[1, 19]  # a point already picked: distance 0 to the earlier picks
    assert fps_validity(xyz, bad) < 1e-6
    bad = idx.clone()
    d = torch.cdist(xyz[0], xyz[0, idx[0, :20]]).min(-1).values
    bad[0, 20] = int(d.argsort()[150])  # a middling point instead of the farthest
    assert fps_validity(xyz, bad) < 0.9


@pytest.mark.slow
def test_chunk_rows_run_on_the_cpu_without_the_modules_the_gpu_image_lacks():
    code = textwrap.dedent(
        """
        import importlib.abc, sys
        class Blocker(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in {"mujoco", "gym_hil", "open3d", "viser", "tyro"}:
                    raise ModuleNotFoundError(f"not on the GPU image: {name}", name=name)
        sys.meta_path.insert(0, Blocker())
        sys.path[:0] = ["bench", "."]
        import torch
        torch.set_num_threads(1)
        import gpu
        gpu.DEVICE = "cpu"
        rows, checks = [], []
        p50 = gpu.bench_chunks("tiny", 1, rows, checks)
        variants = [r[1] for r in rows]
        assert variants == ["eager fp32", "released-style (re-encode per step)",
            "fast bf16 (flash SDPA, no graph)", "fast bf16 + compile + CUDA graph",
            "same, encoders in bf16 too"], variants
        assert all(isinstance(r[2], float) and r[2] > 0 for r in rows), rows
        assert not any("FAILED" in r[5] for r in rows), rows
        assert checks and all(ok for _, ok in checks), checks
        # the returned p50 (the tick row's and the target's) is the default fast path's, not the last row's
        assert p50 == rows[3][2], (p50, rows[3])
        print("ok")
        """
    )
    r = subprocess.run(
        [sys.executable, "-c", code],
        check=False,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
        env={"PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1", "HOME": str(Path.home())},
    )
    assert r.returncode == 0 and r.stdout.strip().endswith("ok"), r.stdout[-2000:] + r.stderr[-3000:]

"""The fast inference path (fp3.model.fast) against the eager path, on the CPU: exact in float64, bf16 within
the issue's 1 mm / 0.5 degree of fp32 on the same noise, the static-buffer runner and the Triton FPS kernel
(through Triton's CPU interpreter, in a subprocess)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from fp3.model import FP3Model, get_config
from fp3.model.fast import ChunkRunner, InferenceConfig, chunk_errors
from fp3.model.normalization import NormStats
from fp3.model.policy import FP3Policy
from robot.geometry import rotation_from_6d, rotation_to_6d

pytestmark = pytest.mark.usefixtures("one_torch_thread")
ROOT = Path(__file__).resolve().parents[1]


def _obs(dtype, seed=0, n=600):
    g = torch.Generator().manual_seed(seed)
    pc = torch.cat(
        [torch.rand(1, 2, 2, n, 3, generator=g) * 1.6 - 0.8, torch.rand(1, 2, 2, n, 3, generator=g)], -1
    )
    return (
        pc.to(dtype),
        torch.rand(1, 2, 7, generator=g).to(dtype),
        torch.randn(1, 1024, generator=g).to(dtype),
    )


def _stats():
    rng = np.random.default_rng(0)
    R = Rotation.random(300, random_state=1).as_matrix()
    actions = np.concatenate(
        [
            rng.uniform([0.3, -0.3, 0.1], [0.7, 0.3, 0.6], (300, 3)),
            rotation_to_6d(R),
            rng.uniform(0, 1, (300, 1)),
        ],
        axis=1,
    )
    return NormStats.from_data(actions, rng.uniform(-1, 1, (300, 7)))


def test_fast_path_in_float64_is_the_eager_chunk():
    """Packed q/k/v, modulations of all steps in one matmul, the static buffers: the same maths to 1e-12."""
    torch.manual_seed(0)
    model = FP3Model(get_config("tiny")).double().eval()
    pc, pr, la = _obs(torch.float64)
    noise = torch.randn(1, 16, 10, dtype=torch.float64)
    ref = model.sample({"point_clouds": pc, "proprio": pr, "lang": la}, noise=noise)
    runner = ChunkRunner(model, config=InferenceConfig(dtype="fp32"), num_inference_steps=10)
    out = runner(pc, pr, la, noise=noise)
    assert out.dtype == torch.float64
    assert (out - ref).abs().max() < 1e-12
    # a second call reuses the static buffers and gives the same chunk for the same inputs
    assert torch.equal(runner(pc, pr, la, noise=noise), out)
    # other inputs in the same buffers: a different chunk, still the eager one
    pc2, pr2, la2 = _obs(torch.float64, seed=1)
    ref2 = model.sample({"point_clouds": pc2, "proprio": pr2, "lang": la2}, noise=noise)
    assert (runner(pc2, pr2, la2, noise=noise) - ref2).abs().max() < 1e-12
    assert (ref2 - ref).abs().max() > 1e-3


@pytest.mark.parametrize(
    "changes",
    [{"action_pos_embed": True}, {"prediction_type": "sample", "obs_horizon": 1}],
    ids=["action-pos-embed", "sample-to1"],
)
def test_fast_path_in_float64_is_the_eager_chunk_for_the_departures(changes):
    """The switches the twin config uses go through the packed decoder and its DDIM loop exactly too."""
    torch.manual_seed(0)
    model = FP3Model(get_config("tiny").replace(**changes)).double().eval()
    pc, pr, la = _obs(torch.float64)
    To = model.cfg.obs_horizon
    pc, pr = pc[:, :To].contiguous(), pr[:, :To].contiguous()
    noise = torch.randn(1, 16, 10, dtype=torch.float64)
    ref = model.sample({"point_clouds": pc, "proprio": pr, "lang": la}, noise=noise)
    out = ChunkRunner(model, config=InferenceConfig(dtype="fp32"), num_inference_steps=10)(
        pc, pr, la, noise=noise
    )
    assert (out - ref).abs().max() < 1e-12


def test_action_position_embedding_tells_the_chunks_steps_apart():
    """Without it (the release) a causal decoder fed one token at every step answers the same at every step:
    attention over equal values is that value; with it the steps differ. Off, the state dict is the release's."""
    from fp3.model.transformer import Denoiser

    for on in (False, True):
        torch.manual_seed(0)
        den = Denoiser(get_config("tiny").replace(action_pos_embed=on)).eval()
        assert ("action_pos" in den.state_dict()) == on
        same = torch.randn(1, 1, 10).expand(2, 16, 10)
        with torch.no_grad():
            out = den(same, torch.tensor([5, 5]), torch.randn(2, 7, 128))
        spread = (out - out[:, :1]).abs().max().item()
        assert (spread > 1e-3) if on else (spread < 1e-5), (on, spread)


def test_fast_path_fp32_matches_eager_fp32():
    torch.manual_seed(1)
    model = FP3Model(get_config("tiny")).eval()
    pc, pr, la = _obs(torch.float32)
    noise = torch.randn(1, 16, 10)
    ref = model.sample({"point_clouds": pc, "proprio": pr, "lang": la}, noise=noise)
    out = ChunkRunner(model, config=InferenceConfig(dtype="fp32", sdpa="math"), num_inference_steps=10)(
        pc, pr, la, noise=noise
    )
    assert (out - ref).abs().max() < 1e-4


@pytest.mark.parametrize("name", ["tiny", pytest.param("large-2-layer", marks=pytest.mark.slow)])
def test_bf16_chunk_is_within_1mm_and_half_a_degree_of_fp32(name):
    """bf16 through FP3Policy (noise drawn into the runner's static buffer from the same seed) against the
    eager fp32 policy. ``large-2-layer``: large's widths (1024, Uni3D-L blocks) at 2 layers each, so it runs
    here; the full depth is measured on the GPU by bench/gpu.py."""
    torch.manual_seed(2)
    cfg = get_config("tiny")
    if name != "tiny":
        large = get_config("large")
        cfg = large.replace(n_enc_layers=2, n_dec_layers=2, point_encoder={"depth": 2, "num_group": 128})
    model = FP3Model(cfg).eval()
    stats = _stats()
    rng = np.random.default_rng(3)
    pcs = {
        v: np.concatenate([rng.uniform(-0.8, 0.8, (2, 800, 3)), rng.uniform(0, 1, (2, 800, 3))], -1).astype(
            np.float32
        )
        for v in cfg.views
    }
    proprio, lang = rng.uniform(-1, 1, (2, 7)), rng.standard_normal(1024).astype(np.float32)
    fp32 = FP3Policy(model, stats, device="cpu", bf16=False)
    fast = FP3Policy(model, stats, device="cpu", inference=InferenceConfig(dtype="bf16"))
    worst = (0.0, 0.0)
    for seed in range(3 if name == "tiny" else 1):
        a = fp32.predict_normalized(point_clouds=pcs, proprio=proprio, lang_embedding=lang, seed=seed)
        b = fast.predict_normalized(point_clouds=pcs, proprio=proprio, lang_embedding=lang, seed=seed)
        assert np.abs(a - b).max() > 0  # it did run in bf16
        mm, deg = chunk_errors(a, b, stats=stats)
        worst = (max(worst[0], mm), max(worst[1], deg))
    print(f"{name}: bf16 vs fp32 worst {worst[0]:.3f} mm, {worst[1]:.3f} deg")
    assert worst[0] < 1.0 and worst[1] < 0.5
    # the encoders in bf16 too (InferenceConfig.encoder_dtype): runs, and is further from fp32 than the
    # default that keeps them fp32 (on the shipped checkpoint 1.33 mm against 0.31 mm)
    bf16_encoders = FP3Policy(
        model, stats, device="cpu", inference=InferenceConfig(dtype="bf16", encoder_dtype="bf16")
    )
    a = fp32.predict_normalized(point_clouds=pcs, proprio=proprio, lang_embedding=lang, seed=0)
    b = bf16_encoders.predict_normalized(point_clouds=pcs, proprio=proprio, lang_embedding=lang, seed=0)
    c = fast.predict_normalized(point_clouds=pcs, proprio=proprio, lang_embedding=lang, seed=0)
    assert np.abs(a - b).max() > np.abs(a - c).max()
    # the model itself stays fp32 (the fast path made its own bf16 copies)
    assert model.dtype == torch.float32


def test_inference_config_refuses_what_it_cannot_do():
    model = FP3Model(get_config("tiny")).eval()
    with pytest.raises(ValueError, match="CUDA"):
        ChunkRunner(model, config=InferenceConfig(cuda_graph=True), num_inference_steps=10)
    with pytest.raises(ValueError, match="dtype"):
        InferenceConfig(dtype="fp16")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="sdpa"):
        InferenceConfig(sdpa="cudnn")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="not both"):
        FP3Policy(model, _stats(), device="cpu", bf16=True, inference=InferenceConfig())


@pytest.mark.slow
def test_compiled_decoder_layer_gives_the_eager_chunk():
    """torch.compile of the one decoder-layer function (CPU inductor here; the GPU bench compiles for CUDA)."""
    pytest.importorskip("torch._inductor")
    torch.manual_seed(4)
    model = FP3Model(get_config("tiny")).eval()
    pc, pr, la = _obs(torch.float32)
    noise = torch.randn(1, 16, 10)
    eager = ChunkRunner(model, config=InferenceConfig(dtype="fp32"), num_inference_steps=10)
    try:
        compiled = ChunkRunner(
            model, config=InferenceConfig(dtype="fp32", compile=True), num_inference_steps=10
        )
        out = compiled(pc, pr, la, noise=noise)
    except (RuntimeError, OSError, ImportError) as e:  # no C++ compiler for inductor's CPU backend here
        pytest.skip(f"torch.compile unavailable here: {type(e).__name__}")
    assert (out - eager(pc, pr, la, noise=noise)).abs().max() < 1e-4


def test_triton_fps_kernel_picks_what_the_torch_loop_picks():
    """The kernel through Triton's CPU interpreter (the GPU bench checks it compiled): same indices and
    priorities as fps_torch, with per-cloud counts, start points and the near-origin skip; the model's
    farthest_point_sample routes to it only inside triton_fps_enabled on CUDA."""
    pytest.importorskip("triton")
    code = textwrap.dedent(
        """
        import torch
        from fp3.model.fps_kernel import fps_torch_priorities, fps_triton_priorities
        from fp3.model.uni3d import farthest_point_sample
        g = torch.Generator().manual_seed(0)
        xyz = torch.rand(3, 200, 3, generator=g) * 2 - 1
        xyz[1, 3:40] = 0.001
        counts = torch.tensor([200, 120, 9]); start = torch.tensor([5, 0, 8])
        for skip in (False, True):
            a, pa = fps_torch_priorities(xyz, 12, counts=counts, start=start, skip_near_origin=skip)
            b, pb = fps_triton_priorities(xyz, 12, counts=counts, start=start, skip_near_origin=skip)
            assert torch.equal(a, b), (a, b)
            assert torch.allclose(pa, pb, rtol=1e-6), (pa, pb)
        assert torch.equal(fps_triton_priorities(xyz, 12)[0], farthest_point_sample(xyz, 12))
        assert (a[2] < 9).all() and len(set(a[2, :9].tolist())) == 9
        print("ok")
        """
    )
    env = {**os.environ, "TRITON_INTERPRET": "1", "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    r = subprocess.run(
        [sys.executable, "-c", code],
        check=False,
        env=env,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0 and r.stdout.strip().endswith("ok"), r.stderr[-3000:]


@pytest.mark.parametrize("skip", [False, True])
def test_triton_fps_kernel_compiles_for_hopper_without_spilling(skip):
    """The kernel compiled ahead for an H100 (sm_90, no GPU needed) with the options it is launched with: at the
    largest block it holds the cloud in registers (no local-memory spills in the PTX), and it has no fused
    multiply-add (its distances round as the torch loop's, so a near-tie picks the same point)."""
    triton = pytest.importorskip("triton")
    try:
        from triton.backends.compiler import GPUTarget
        from triton.compiler import ASTSource
    except ImportError:
        pytest.skip("this Triton has no ahead-of-time compile API")
    from fp3.model.fps_kernel import LAUNCH_OPTIONS, MAX_RESIDENT, _kernel

    sig = {
        "xyz_ptr": "*fp32",
        "counts_ptr": "*i32",
        "start_ptr": "*i32",
        "out_ptr": "*i64",
        "pri_ptr": "*fp32",
    }
    sig |= {"N": "i32", "n_pick": "i32", "SKIP": "constexpr", "BLOCK": "constexpr"}
    src = ASTSource(fn=_kernel(), signature=sig, constexprs={"SKIP": skip, "BLOCK": MAX_RESIDENT})
    compiled = triton.compile(
        src, target=GPUTarget("cuda", 90, 32), options={"num_warps": 16, **LAUNCH_OPTIONS}
    )
    assert "cubin" in compiled.asm
    assert ".local" not in compiled.asm["ptx"]
    assert "fma." not in compiled.asm["ptx"]


def test_fast_and_policy_do_not_import_each_other():
    """policy.py imports fast.py (ChunkRunner, InferenceConfig), so fast.py must not import policy.py, not
    even lazily inside a function (issue 26 item 9). Read from the source, as tests/test_import_graph.py does;
    then no cycle at all among fp3.model's modules."""
    from test_import_graph import imported_modules

    pkg = ROOT / "fp3" / "model"
    graph = {
        f"fp3.model.{p.stem}": {
            name
            for _, name in imported_modules(p.read_text(), package="fp3.model")
            if name.startswith("fp3.model.")
        }
        for p in sorted(pkg.glob("*.py"))
        if p.name != "__init__.py"
    }
    assert "fp3.model.fast" in graph["fp3.model.policy"]
    assert "fp3.model.policy" not in graph["fp3.model.fast"]

    def cycle_from(start: str, node: str, seen: tuple[str, ...]) -> tuple[str, ...] | None:
        for nxt in sorted(graph.get(node, ())):
            if nxt == start:
                return (*seen, nxt)
            if nxt not in seen:
                found = cycle_from(start, nxt, (*seen, nxt))
                if found:
                    return found
        return None

    cycles = [c for m in graph if (c := cycle_from(m, m, (m,)))]
    assert cycles == []


def test_chunk_errors_measures_in_robot_units():
    """chunk_errors un-normalises and compares flange positions (mm) and rotations (degrees): a chunk moved
    by 2 mm and turned by 0.3 degrees about z reads exactly that."""
    stats = _stats()
    rng = np.random.default_rng(3)
    a = stats.unnormalize_action(rng.uniform(-0.9, 0.9, (16, 10)))
    b = a.copy()
    b[:, 0] += 0.002
    turn = Rotation.from_euler("z", 0.3, degrees=True).as_matrix()
    b[:, 3:9] = rotation_to_6d(rotation_from_6d(a[:, 3:9]) @ turn)
    mm, deg = chunk_errors(stats.normalize_action(a), stats.normalize_action(b), stats=stats)
    assert mm == pytest.approx(2.0, abs=1e-6)
    assert deg == pytest.approx(0.3, abs=1e-4)

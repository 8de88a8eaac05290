"""The inference API: the last two observations in, a 16-step action chunk in robot units out.

``FP3Policy.predict`` takes, for the frames (t-1, t):

* ``point_clouds``: ``{view: (2, N, 6)}`` float arrays, xyz in metres in the robot base frame, rgb in [0, 1]
  (views as in the model config, ``wrist`` and ``third_person`` by default);
* ``proprio``: (2, 7): DROID ``cartesian_position`` of the flange (xyz m, extrinsic Euler "xyz" rad, scipy
  lowercase) then the gripper position in [0, 1] (:func:`proprio_from_state` builds it from a RobotState);
* ``instruction`` (a string, embedded by the frozen CLIP with an on-disk cache) or ``lang_embedding`` (1024,).

It returns a :class:`ModelChunk`: (16, 4, 4) float64 target poses ``T_base_flange`` and (16,) gripper
positions, un-normalised with the checkpoint's stats. The release executes indices To-1 .. To-1+Ta-1 (1..8).

The point encoders and the fusion encoder run once per chunk; only the decoder runs per denoising step. On a
CUDA device the model runs under bf16 autocast; ``cuda_graph=True`` captures the whole chunk (encoders,
FPS loop and denoising loop) in one CUDA graph, ``compile=True`` wraps the per-step denoiser in torch.compile.
``inference=InferenceConfig(...)`` selects the fast path instead (:mod:`fp3.model.fast`: bf16 weights, packed
decoder with its modulations computed once per chunk, SDPA backend, compiled decoder layer, one CUDA graph with
static buffers, Triton FPS); the eager fp32 path above stays the reference.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from fp3.model.fast import ChunkRunner, InferenceConfig
from fp3.model.model import FP3Model
from fp3.model.normalization import NormStats


class PolicyInputError(ValueError):
    """An observation that does not fit the policy (names the input and the expected shape)."""


@dataclasses.dataclass(frozen=True)
class ModelChunk:
    """The network's prediction: ``T_base_flange`` (Tp, 4, 4) float64 flange targets in the base frame,
    ``gripper`` (Tp,) in [0, 1], and what a robot-level :class:`robot.chunk.ActionChunk` does not carry: the
    raw output ``normalized`` (Tp, 10) in [-1, 1] and the indices to execute, ``execute_start`` ..
    ``execute_start + execute_steps - 1`` (To-1 .. To-1+Ta-1)."""

    T_base_flange: np.ndarray
    gripper: np.ndarray
    normalized: np.ndarray
    execute_start: int
    execute_steps: int

    @property
    def executable(self) -> slice:
        return slice(self.execute_start, self.execute_start + self.execute_steps)


def proprio_from_state(state: Any) -> np.ndarray:
    """(7,) proprio of a :class:`robot.types.RobotState`: ``cartesian_position`` (6) then gripper position."""
    return np.concatenate(
        [np.asarray(state.cartesian_position, dtype=np.float64), [float(state.gripper_position)]]
    )


def actions_to_robot(actions: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Un-normalised (T, 10) actions -> ((T, 4, 4) flange poses, (T,) gripper clipped to [0, 1])."""
    from robot.geometry import rotation_from_6d

    a = np.asarray(actions, dtype=np.float64)
    T = np.tile(np.eye(4), (a.shape[0], 1, 1))
    T[:, :3, :3] = rotation_from_6d(a[:, 3:9])
    T[:, :3, 3] = a[:, :3]
    return T, np.clip(a[:, 9], 0.0, 1.0)


class FP3Policy:
    """FP3 at inference: owns the model (eval mode), its normalisation stats and the language cache."""

    def __init__(
        self,
        model: FP3Model,
        stats: NormStats,
        *,
        device: str | torch.device | None = None,
        language: Any | None = None,
        num_inference_steps: int | None = None,
        bf16: bool | None = None,
        compile: bool = False,
        cuda_graph: bool = False,
        inference: InferenceConfig | None = None,
    ) -> None:
        if stats is None:
            raise ValueError(
                "FP3Policy needs the action normalisation stats (this checkpoint has none: train it first)"
            )
        self.device = torch.device(device) if device is not None else next(model.parameters()).device
        self.model = model.to(self.device).eval()
        self.cfg = model.cfg
        self.stats = stats
        self.language = language
        self.num_inference_steps = num_inference_steps or self.cfg.num_inference_steps
        self.bf16 = (self.device.type == "cuda") if bf16 is None else bf16
        if cuda_graph and self.device.type != "cuda":
            raise ValueError("cuda_graph=True needs a CUDA device")
        if cuda_graph and self.cfg.augment_at_inference:
            raise ValueError("cuda_graph=True needs deterministic encoders (augment_at_inference False)")
        self.cuda_graph = cuda_graph
        self._graphs: dict[tuple, tuple] = {}
        self._denoise = torch.compile(self.model.denoiser.denoise) if compile else self.model.denoiser.denoise
        self.inference = inference
        self._runner: ChunkRunner | None = None
        if inference is not None:
            if bf16 is not None or compile or cuda_graph:
                raise ValueError(
                    "give either inference=InferenceConfig(...) or bf16/compile/cuda_graph, not both"
                )
            self._runner = ChunkRunner(
                self.model, config=inference, num_inference_steps=self.num_inference_steps
            )

    @classmethod
    def from_checkpoint(
        cls,
        path: str | Path,
        *,
        device: str | torch.device | None = None,
        language_cache: str | Path | None = None,
        clip_weights: str | Path | None = None,
        allow_pickle: bool = False,
        **kwargs: Any,
    ) -> FP3Policy:
        """From our checkpoint folder, or a released FP3 ``.pth`` (recognised by being a file, not a folder)."""
        from fp3.model.checkpoint import load_checkpoint, load_release_checkpoint
        from fp3.model.device import check_device

        dev = check_device(device) if not isinstance(device, torch.device) else device
        p = Path(path)
        if p.is_file() and p.suffix != ".safetensors":
            model, stats, _ = load_release_checkpoint(p, allow_pickle=allow_pickle, device=dev)
        else:
            model, stats, _ = load_checkpoint(p, device=dev)
        language = None
        if language_cache is not None:
            from fp3.model.language import EmbeddingCache

            language = EmbeddingCache(language_cache, weights=clip_weights)
        return cls(model, stats, device=dev, language=language, **kwargs)

    # ------------------------------------------------------------------------------------------ inputs
    def _inputs(
        self, point_clouds, proprio, instruction, lang_embedding
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        cfg = self.cfg
        missing = [v for v in cfg.views if v not in point_clouds]
        if missing:
            raise PolicyInputError(
                f"point_clouds lacks view(s) {missing}; this policy's views are {list(cfg.views)}"
            )
        pcs = []
        for v in cfg.views:
            a = np.asarray(point_clouds[v], dtype=np.float32)
            if a.ndim != 3 or a.shape[0] != cfg.obs_horizon or a.shape[2] != 6:
                raise PolicyInputError(
                    f"point_clouds[{v!r}] must be ({cfg.obs_horizon}, N, 6), got {a.shape}"
                )
            pcs.append(a)
        if len({a.shape for a in pcs}) != 1:
            raise PolicyInputError(
                f"all views need the same number of points, got {[a.shape[1] for a in pcs]}"
            )
        pc = torch.from_numpy(np.stack(pcs, axis=1)[None]).to(self.device)
        pr = np.asarray(proprio, dtype=np.float64)
        if pr.shape != (cfg.obs_horizon, cfg.proprio_dim):
            raise PolicyInputError(f"proprio must be ({cfg.obs_horizon}, {cfg.proprio_dim}), got {pr.shape}")
        if cfg.normalize_proprio:
            pr = self.stats.normalize_proprio(pr)
        if lang_embedding is None:
            if instruction is None:
                raise PolicyInputError("give the instruction (a string) or its lang_embedding")
            if self.language is None:
                raise PolicyInputError(
                    "this policy has no language cache: build it with language_cache=... or pass lang_embedding"
                )
            lang_embedding = self.language.get(instruction)
        le = np.asarray(lang_embedding, dtype=np.float32).reshape(-1)
        if le.shape != (cfg.lang_dim,):
            raise PolicyInputError(f"lang_embedding must have {cfg.lang_dim} numbers, got {le.shape[0]}")
        return (
            pc,
            torch.from_numpy(pr.astype(np.float32)[None]).to(self.device),
            torch.from_numpy(le[None]).to(self.device),
        )

    # ------------------------------------------------------------------------------------------ running
    def _run(
        self, pc: torch.Tensor, proprio: torch.Tensor, lang: torch.Tensor, noise: torch.Tensor
    ) -> torch.Tensor:
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.bf16):
            context = self.model.context({"point_clouds": pc, "proprio": proprio, "lang": lang})
            sampler = self.model.sampler(self.num_inference_steps)
            return sampler.run(lambda x, t: self._denoise(x, t, context), noise)

    def _run_graph(self, pc, proprio, lang, noise) -> torch.Tensor:
        key = (tuple(pc.shape),)
        if key not in self._graphs:
            static = [t.clone() for t in (pc, proprio, lang, noise)]
            stream = torch.cuda.Stream()
            stream.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(stream):
                for _ in range(2):  # warm-up outside the graph (cuBLAS handles, autotuning)
                    self._run(*static)
            torch.cuda.current_stream().wait_stream(stream)
            graph = torch.cuda.CUDAGraph()
            with torch.cuda.graph(graph):
                out = self._run(*static)
            self._graphs[key] = (graph, static, out)
        graph, static, out = self._graphs[key]
        for dst, src in zip(static, (pc, proprio, lang, noise)):
            dst.copy_(src)
        graph.replay()
        return out.clone()

    @torch.no_grad()
    def predict_normalized(
        self,
        *,
        point_clouds: Mapping[str, npt.ArrayLike],
        proprio: npt.ArrayLike,
        instruction: str | None = None,
        lang_embedding: npt.ArrayLike | None = None,
        seed: int | None = None,
    ) -> np.ndarray:
        """The (Tp, 10) chunk in the model's normalised units, [-1, 1]."""
        pc, pr, le = self._inputs(point_clouds, proprio, instruction, lang_embedding)
        gen = None
        if seed is not None:
            gen = torch.Generator(device=self.device).manual_seed(int(seed))
        if self._runner is not None:  # the noise is drawn into the runner's static buffer, same draw as below
            return self._runner(pc, pr, le, generator=gen)[0].float().cpu().numpy()
        noise = torch.randn(
            (1, self.cfg.pred_horizon, self.cfg.action_dim), device=self.device, generator=gen
        )
        out = self._run_graph(pc, pr, le, noise) if self.cuda_graph else self._run(pc, pr, le, noise)
        return out[0].float().cpu().numpy()

    def predict(
        self,
        *,
        point_clouds: Mapping[str, npt.ArrayLike],
        proprio: npt.ArrayLike,
        instruction: str | None = None,
        lang_embedding: npt.ArrayLike | None = None,
        seed: int | None = None,
    ) -> ModelChunk:
        """The 16-step chunk in robot units (see the module doc for the inputs)."""
        norm = self.predict_normalized(
            point_clouds=point_clouds,
            proprio=proprio,
            instruction=instruction,
            lang_embedding=lang_embedding,
            seed=seed,
        )
        T, grip = actions_to_robot(self.stats.unnormalize_action(norm))
        return ModelChunk(
            T_base_flange=T,
            gripper=grip,
            normalized=norm,
            execute_start=self.cfg.obs_horizon - 1,
            execute_steps=self.cfg.action_horizon,
        )

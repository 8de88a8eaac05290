"""Chunk policies: FP3 behind the runner's protocol, and a scripted one for trying the loop without a model.

:class:`FP3ChunkPolicy` turns the observation history into what ``fp3.model.policy.FP3Policy.predict``
takes (per-view clouds ``(To, N, 6)`` from ``fp3.perception``, DROID proprio ``(To, 7)``, the instruction or
its embedding) and its output into an :class:`~robot.chunk.ActionChunk`. The network and the perception
are imported only when this policy is built.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from robot.chunk import ActionChunk
from robot.geometry import FloatArray, make_pose
from robot.types import Observation

log = logging.getLogger(__name__)


class PolicyUnavailableError(RuntimeError):
    """The policy cannot be built (a missing package, module or file); the message says what to do."""


class FP3ChunkPolicy:
    """FP3 (``fp3.model.policy.FP3Policy``) as a :class:`~robot.chunk.ChunkPolicy`.

    Args:
        policy: a loaded ``FP3Policy``.
        lang_embedding: a fixed (lang_dim,) embedding to use instead of encoding the instruction (a zero
            vector for checkpoints without language); None encodes the instruction with the policy's cache.
        perception: a ``fp3.perception.PerceptionConfig`` (default: FP3's 4000 points per view).
        seed: seeds the diffusion noise of each chunk (chunk k uses ``seed + k``); None draws fresh noise.
    """

    def __init__(
        self,
        policy: Any,
        *,
        lang_embedding: np.ndarray | None = None,
        perception: Any = None,
        seed: int | None = None,
    ) -> None:
        from fp3.perception import PerceptionConfig, clouds_from_observation

        self.policy = policy
        self.lang_embedding = lang_embedding
        self.perception = perception or PerceptionConfig()
        self._clouds = clouds_from_observation
        self.seed = seed
        self._calls = 0
        self._cloud_cache: dict[int, dict[str, np.ndarray]] = {}

    @classmethod
    def from_checkpoint(
        cls,
        path: str | Path,
        *,
        device: str | None = None,
        language_cache: str | Path | None = None,
        clip_weights: str | Path | None = None,
        zero_language: bool = False,
        seed: int | None = None,
    ) -> FP3ChunkPolicy:
        """Load a checkpoint (our folder or a released ``.pth``) with ``FP3Policy.from_checkpoint``."""
        try:
            from fp3.model.policy import FP3Policy
        except ImportError as exc:
            raise PolicyUnavailableError(
                f"the FP3 network (fp3.model.policy.FP3Policy) cannot be imported: {exc}. It lands with the "
                "network issue; until then use --scripted to try the loop and the viewer."
            ) from exc
        p = Path(path)
        if not p.exists():
            raise PolicyUnavailableError(f"checkpoint {p}: no such file or folder")
        policy = FP3Policy.from_checkpoint(
            p, device=device, language_cache=language_cache, clip_weights=clip_weights
        )
        lang = None
        if zero_language:
            lang = np.zeros(int(policy.cfg.lang_dim), dtype=np.float32)
        elif language_cache is None:
            raise PolicyUnavailableError(
                "no way to embed the instruction: give --language-cache DIR (a CLIP embedding cache, with "
                "--clip-weights FILE to fill it), or --zero-language for a checkpoint trained without "
                "language"
            )
        return cls(policy, lang_embedding=lang, perception=checkpoint_perception(p), seed=seed)

    @property
    def views(self) -> tuple[str, ...]:
        return tuple(self.policy.cfg.views)

    @property
    def horizons(self) -> dict[str, int]:
        """The observation, prediction and action horizons the network was trained with (its config's)."""
        cfg = self.policy.cfg
        return {
            "obs_horizon": int(cfg.obs_horizon),
            "pred_horizon": int(cfg.pred_horizon),
            "action_horizon": int(cfg.action_horizon),
        }

    def reset(self) -> None:
        self._cloud_cache.clear()

    def predict_chunk(self, history: Sequence[Observation], instruction: str) -> ActionChunk:
        from fp3.model.policy import proprio_from_state

        per_obs = [self._obs_clouds(o) for o in history]
        missing = [v for v in self.views if v not in per_obs[-1]]
        if missing:
            raise ValueError(
                f"the observation has no camera for view(s) {missing}; the policy needs {list(self.views)}"
            )
        clouds = {v: np.stack([c[v] for c in per_obs]) for v in self.views}
        proprio = np.stack([proprio_from_state(o.robot) for o in history])
        seed = None if self.seed is None else self.seed + self._calls
        self._calls += 1
        out = self.policy.predict(
            point_clouds=clouds,
            proprio=proprio,
            instruction=None if self.lang_embedding is not None else instruction,
            lang_embedding=self.lang_embedding,
            seed=seed,
        )
        return ActionChunk(
            T_base_flange=np.asarray(out.T_base_flange, dtype=np.float64),
            gripper=np.asarray(out.gripper, dtype=np.float64),
            clouds=per_obs[-1],
        )

    def _obs_clouds(self, obs: Observation) -> dict[str, np.ndarray]:
        # The same observation appears in two consecutive histories; make its clouds once.
        key = obs.timestamp_ns
        if key not in self._cloud_cache:
            if len(self._cloud_cache) > 4:
                self._cloud_cache.pop(next(iter(self._cloud_cache)))
            self._cloud_cache[key] = self._clouds(obs, self.perception)
        return self._cloud_cache[key]


def runner_horizons(policy: Any, *, action_horizon: int | None = None) -> dict[str, int]:
    """The ``RunnerConfig`` horizons for ``policy``: those it was trained with (its ``horizons``; the runner's
    defaults for a policy without them, such as the scripted ones), with ``action_horizon`` executing fewer
    of each chunk's actions when given.

    Raises:
        ConfigError: ``action_horizon`` is not in 1 .. the trained one (a chunk past it was never trained).
    """
    from robot.errors import ConfigError

    horizons = dict(getattr(policy, "horizons", None) or {})
    if action_horizon is None:
        return horizons
    trained = horizons.get("action_horizon")
    if trained is not None and not 1 <= action_horizon <= trained:
        raise ConfigError(
            f"--action-horizon {action_horizon} contradicts the checkpoint, trained to execute {trained} "
            f"actions per chunk: give 1..{trained}, or leave it out"
        )
    if action_horizon < 1:
        raise ConfigError(f"--action-horizon must be >= 1, got {action_horizon}")
    return {**horizons, "action_horizon": int(action_horizon)}


def checkpoint_perception(path: str | Path) -> Any:
    """The ``PerceptionConfig`` a checkpoint's training data was converted with (its ``extra.json``
    ``perception``), or FP3's default (4000 points, the released 1 m box) when it records none (a released
    ``.pth``, an older checkpoint)."""
    from fp3.model.checkpoint import load_extra
    from fp3.perception import PerceptionConfig

    extra = Path(path) / "extra.json"
    recorded = load_extra(path).get("perception") if Path(path).is_dir() else None
    if not recorded:
        return PerceptionConfig()
    fields = {f.name for f in dataclasses.fields(PerceptionConfig)}
    unknown = sorted(set(recorded) - fields)
    if unknown:
        raise PolicyUnavailableError(f"{extra}: perception settings this version does not know: {unknown}")
    kw = {k: tuple(v) if isinstance(v, list) else v for k, v in recorded.items()}
    config = PerceptionConfig(**kw)
    log.info("clouds as the training data's: %s", config)
    return config


@dataclasses.dataclass(frozen=True)
class CircleConfig:
    """A scripted motion: the flange traces a horizontal circle above the table, the gripper opens and closes.

    Attributes:
        center: circle centre (m, base frame).
        radius: (m).
        period_s: one lap (s).
        control_hz: the control rate the chunk's steps are spaced at.
        pred_horizon: actions per chunk.
        obs_horizon: observations per prediction (index To-1 is the current tick).
    """

    center: tuple[float, float, float] = (0.5, 0.0, 0.35)
    radius: float = 0.08
    period_s: float = 8.0
    control_hz: float = 15.0
    pred_horizon: int = 16
    obs_horizon: int = 2


class ScriptedCirclePolicy:
    """A chunk policy without a network: each chunk is the next 16 steps of a circle, pointing down.

    It is a test and demo agent, not a learned policy: it ignores the clouds and the instruction.
    """

    def __init__(self, config: CircleConfig | None = None) -> None:
        self.config = config or CircleConfig()
        self._t0: int | None = None
        self._p0: np.ndarray | None = None

    def reset(self) -> None:
        self._t0 = None
        self._p0 = None

    def predict_chunk(self, history: Sequence[Observation], instruction: str) -> ActionChunk:
        c = self.config
        now = history[-1].timestamp_ns
        if self._t0 is None:
            self._t0 = now
            self._p0 = history[-1].robot.T_base_flange[:3, 3].copy()
        t_now = (now - self._t0) / 1e9
        steps = np.arange(c.pred_horizon) - (c.obs_horizon - 1)
        t = t_now + steps / c.control_hz
        T = np.stack([self.pose_at(float(s)) for s in t])
        gripper = 0.5 - 0.5 * np.cos(2 * np.pi * t / c.period_s)
        return ActionChunk(T_base_flange=T, gripper=gripper)

    def pose_at(self, t: float) -> FloatArray:
        """The scripted flange pose at ``t`` s after the episode's first observation.

        It eases (over 3 s) from where the flange was at the first observation onto the circle.
        """
        c = self.config
        a = 2 * np.pi * t / c.period_s
        on_circle = np.array(c.center) + c.radius * np.array([np.cos(a), np.sin(a), 0.0])
        start = on_circle if self._p0 is None else self._p0
        s = min(1.0, max(t, 0.0) / 3.0)
        ease = s * s * (3 - 2 * s)
        return make_pose(np.diag([1.0, -1.0, -1.0]), start + ease * (on_circle - start))

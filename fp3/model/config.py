"""FP3 network configurations as data: frozen dataclasses saved (as JSON) with every checkpoint.

Three named configs:

* ``large``: the released FP3 (``horipse01/3d-foundation-policy``): two separate Uni3D-L point encoders,
  width 1024, an 18-layer fusion encoder and a 24-layer adaLN causal decoder: 1,302,338,186 parameters.
* ``base``: our reading of the paper's FP3-Base ablation (about 365M). The released code has no such config,
  so this is a documented choice: two Uni3D-B encoders (``eva02_base_patch14_448`` blocks, width 768, 12 layers)
  and a ViT-Base-width transformer (768 wide, 12 heads) with 8 fusion-encoder and 12 decoder layers (the
  depths are the ones that land nearest 365M while keeping the release's encoder:decoder ratio close to 3:4).
* ``tiny``: for CPU work and tests: Uni3D-Ti-width point encoders (``eva02_tiny_patch14_224`` blocks, width
  192) cut to 2 blocks, each cloud thinned to 1024 points, 64 groups of 16 points and a narrow mini-PointNet;
  a 128-wide transformer with 2 + 2 layers; 3.3M parameters.
* ``twin``: ``tiny`` cut to what trains a twin task on two CPU cores: 256 points and 32 groups per view, one
  ViT block, one observation frame, the clean chunk as the diffusion target (``prediction_type`` "sample").

Departures from the release are switches on :class:`ModelConfig`; their defaults are what a user expects
(see the field docstrings and docs/model.md).
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any, Literal

#: what the denoiser may predict: the noise (the release) or the clean chunk (DP3's choice, a departure)
PREDICTION_TYPES: tuple[str, ...] = ("epsilon", "sample")

#: names of the camera views, in the released token order (hand camera first). Our roles (robot.types.CameraRole).
DEFAULT_VIEWS: tuple[str, ...] = ("wrist", "third_person")


class ConfigError(ValueError):
    """A model config that cannot be built or read (names the field at fault)."""


@dataclasses.dataclass(frozen=True)
class PointEncoderConfig:
    """One view's Uni3D point encoder (``baaivision/Uni3D: models/point_encoder.py``, as FP3 uses it).

    Input: (B, N, 6) float32, xyz in metres in the robot base frame and rgb in [0, 1]. No centring or scaling.
    """

    timm_model: str = "eva02_large_patch14_448"
    """timm model whose ``blocks``/``norm``/``fc_norm`` form the trunk (Uni3D-L = ``eva02_large_patch14_448``)"""
    depth: int | None = None
    """override of the timm model's depth (number of blocks); None keeps timm's (24 for Uni3D-L)"""
    width: int = 1024
    """the trunk's width (timm ``embed_dim``; Uni3D's ``pc_feat_dim``); checked against the timm model"""
    embed_dim: int = 1024
    """output width of ``trans2embed`` (the CLIP embedding size in Uni3D)"""
    num_group: int = 512
    """number of farthest-point-sampled centres (patches)"""
    group_size: int = 32
    """k of the kNN neighbourhood of each centre (Uni3D's release scripts use 64; FP3 32)"""
    pointnet_dims: tuple[int, int, int, int] = (128, 256, 512, 512)
    """mini-PointNet widths: first_conv hidden, first_conv out, second_conv hidden, output (Uni3D ``pc_encoder_dim``)"""
    pos_hidden: int = 128
    """hidden width of the centre-position MLP (3 -> pos_hidden -> width)"""
    patch_dropout: float = 0.5
    """fraction of group tokens dropped (CLS kept); FP3 hard-codes 0.5"""
    drop_path_rate: float = 0.2
    """stochastic depth of the trunk, rising linearly over the blocks (timm); off in eval mode"""
    point_dropout_max: float = 0.8
    """max ratio of the random point dropout (ratio ~ U(0, max) per cloud; dropped points copy the first point)"""
    max_points: int | None = None
    """if set, a cloud with more points is thinned to this many (evenly strided) before grouping; None (the
    release) uses every point. Only ``tiny`` sets it, to keep CPU inference cheap"""
    fps_skip_near_origin: bool = False
    """True never picks points with |p|^2 <= 1e-3 m^2 as centres after the first, so zeroed (invalid) points at
    the base origin never become patches. False is the release: the FPS kernel it calls (openpoints'
    ``furthest_point_sample``) has that skip commented out, so an origin point can be picked. Our clouds pad
    by repeating valid points (:func:`fp3.perception.cloud.pad_by_repeat`), so only NaN points (zeroed by
    the model, as released) are ever at the origin"""
    cls_pos_init_std: float = 0.02
    """DEPARTURE: std of the normal initialisation of ``cls_pos``, the CLS token's position embedding. The release
    draws it with ``randn`` (std 1.0), harmless there because it always loads Uni3D or FP3 weights over it; from
    scratch a CLS of norm about sqrt(width) swamps the patch tokens (norm about 2), and the encoder's output
    barely depends on its cloud (docs/model.md gives the measurement). 0.02 is the ViT convention. Loaded
    weights replace it, so it changes nothing when a Uni3D or FP3 checkpoint is loaded; 1.0 is the release"""
    pos_embed_init_gain: float = 10.0
    """DEPARTURE: factor on PyTorch's default initialisation of the first layer of the centre-position MLP. That
    default suits inputs of unit scale, but the centres are base-frame metres that differ by tenths of a metre
    across the workspace, so at gain 1 the position tokens hardly change with where things are and a
    from-scratch encoder learns to use them very slowly (docs/model.md gives the measurement). At 10, a 10 cm
    move changes each pre-activation by about 0.3. Loaded weights replace it (nothing changes when a Uni3D or
    FP3 checkpoint is loaded); 1.0 is the release"""


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """The whole FP3 network and its diffusion settings. Defaults are the released FP3 (``large``).

    Departure switches (defaults are what a user expects, not the release's behaviour):

    * ``augment_at_inference`` (default False): the release runs its point dropout U(0, 0.8) and patch dropout
      0.5 in every forward pass, at inference too (no ``self.training`` gate), which makes predictions noisy
      beyond the diffusion noise. We apply both only in training mode; set True to get the release's behaviour.

    Kept exactly as released (no switch needed, listed so nobody "fixes" them by accident): no positional
    embedding in the fusion encoder or the decoder; the adaLN modulation Linear keeps PyTorch's default (non-zero)
    init; the modulation is ``shift + LN(x) * scale`` (not ``x * (1 + scale)``); proprio is not normalised
    (``normalize_proprio`` False); the ReLU after each point encoder; mean pooling of the 7 fusion tokens.
    """

    name: str = "large"
    """config name (large, base, tiny, or a user's own)"""
    views: tuple[str, ...] = DEFAULT_VIEWS
    """camera views in token order; each has its own point encoder unless ``share_view_encoder``"""
    share_view_encoder: bool = False
    """one point encoder for all views (the release has two separate ones)"""
    point_encoder: PointEncoderConfig = dataclasses.field(default_factory=PointEncoderConfig)
    """per-view Uni3D encoder"""
    num_points: int = 4000
    """nominal points per view (the encoder takes any N >= group_size; the released data has 4000 or 8000)"""
    proprio_dim: int = 7
    """proprio: DROID ``cartesian_position`` (6: xyz m + extrinsic Euler "xyz" rad) then gripper position (1)"""
    lang_dim: int = 1024
    """width of the frozen CLIP text embedding (EVA02-E-14-plus: 1024)"""
    action_dim: int = 10
    """action: absolute flange position (3, m, base frame) + 6D rotation (first two rows of R) + gripper (1)"""
    obs_horizon: int = 2
    """To: observation frames (t-1, t)"""
    pred_horizon: int = 16
    """Tp: actions per chunk"""
    action_horizon: int = 8
    """Ta: actions executed per chunk (indices To-1 .. To-1+Ta-1)"""
    width: int = 1024
    """transformer width (``embed_dim`` of the release)"""
    n_heads: int = 16
    """attention heads in the fusion encoder and the decoder"""
    n_enc_layers: int = 18
    """fusion-encoder depth"""
    n_dec_layers: int = 24
    """causal adaLN decoder depth"""
    state_hidden: int = 512
    """hidden width of the proprio MLP (proprio -> hidden -> Mish -> width)"""
    mlp_size: int = 2048
    """hidden width of the output head (width -> mlp_size -> GELU -> action_dim)"""
    attn_pdrop: float = 0.3
    """attention dropout (training only)"""
    resid_pdrop: float = 0.1
    """dropout after each attention output projection (training only)"""
    mlp_pdrop: float = 0.05
    """dropout after each block MLP (training only)"""
    num_train_timesteps: int = 100
    """diffusion training steps (DDIM as released)"""
    num_inference_steps: int = 10
    """DDIM sampling steps (release 10; the paper says 16)"""
    beta_schedule: str = "squaredcos_cap_v2"
    """diffusers beta schedule"""
    prediction_type: Literal["epsilon", "sample"] = "epsilon"
    """what the denoiser predicts: "epsilon", the noise, as released; DEPARTURE when "sample": the clean
    (normalised) chunk, as DP3 does, trained by MSE to the chunk, each DDIM step taking epsilon from the
    predicted x0. On a CPU budget it gives far smoother chunks for the same training (docs/model.md)"""
    clip_sample: bool = True
    """clip the predicted x0 to [-1, 1] at every DDIM step"""
    set_alpha_to_one: bool = True
    """DDIM's final alpha_cumprod is 1"""
    steps_offset: int = 0
    """DDIM timestep offset"""
    noise_samples: int = 8
    """K: noise samples per training item sharing one condition (release 8)"""
    augment_at_inference: bool = False
    """DEPARTURE: False applies point dropout and patch dropout only in training mode; True as released (always)"""
    normalize_proprio: bool = False
    """min-max normalise proprio with the checkpoint's stats (the release feeds it raw: False)"""
    action_pos_embed: bool = False
    """DEPARTURE when True: a learned position embedding (1, Tp, width) added to the decoder's action tokens
    (initialised N(0, 0.02)). The release has none: its causal decoder can tell the chunk's steps apart only
    by how many tokens each one sees. False (the release) adds no parameter, so released weights still load"""
    proprio_angles: Literal["raw", "sincos"] = "raw"
    """DEPARTURE when "sincos": the network sees the 3 Euler angles of the proprio as (sin, cos) pairs (10 inputs
    instead of 7). "raw" is the release. A top-down gripper has roll at +-pi, where DROID's Euler angles jump by
    2 pi from one tick to the next, so a raw input flips sign at random; sin/cos is continuous there"""

    def __post_init__(self) -> None:
        if self.proprio_angles not in ("raw", "sincos"):
            raise ConfigError(
                f"model config {self.name!r}: proprio_angles must be 'raw' or 'sincos', got {self.proprio_angles!r}"
            )
        if self.proprio_angles == "sincos" and self.proprio_dim != 7:
            raise ConfigError(
                f"model config {self.name!r}: proprio_angles 'sincos' needs DROID's 7-D proprio, not {self.proprio_dim}"
            )
        if self.width % self.n_heads:
            raise ConfigError(
                f"model config {self.name!r}: width {self.width} is not divisible by n_heads {self.n_heads}"
            )
        if not self.views:
            raise ConfigError(f"model config {self.name!r}: views is empty")
        if len(set(self.views)) != len(self.views):
            raise ConfigError(f"model config {self.name!r}: views has duplicates: {self.views}")
        if not 0 < self.action_horizon <= self.pred_horizon - self.obs_horizon + 1:
            raise ConfigError(
                f"model config {self.name!r}: action_horizon {self.action_horizon} does not fit the chunk"
            )
        if self.num_inference_steps < 1 or self.num_inference_steps > self.num_train_timesteps:
            raise ConfigError(
                f"model config {self.name!r}: num_inference_steps must be in 1..num_train_timesteps"
            )
        if self.prediction_type not in PREDICTION_TYPES:
            raise ConfigError(
                f"model config {self.name!r}: prediction_type must be one of {list(PREDICTION_TYPES)}, "
                f"got {self.prediction_type!r}"
            )

    @property
    def num_obs_tokens(self) -> int:
        """Tokens into the fusion encoder: 1 language + To proprio + To * views point clouds (7 as released)."""
        return 1 + self.obs_horizon + self.obs_horizon * len(self.views)

    def replace(self, *, source: str = "model config change", **changes: Any) -> ModelConfig:
        """A copy with some fields changed (``point_encoder`` may be given as a dict of its changes); an unknown
        field or a value of the wrong kind is a :class:`ConfigError` naming ``source``."""
        changes = {k: tuple(v) if isinstance(v, list) else v for k, v in changes.items()}
        pe = changes.pop("point_encoder", None)
        if isinstance(pe, dict):
            pe_changes = {k: tuple(v) if isinstance(v, list) else v for k, v in pe.items()}
            changes["point_encoder"] = _build(
                PointEncoderConfig,
                {**dataclasses.asdict(self.point_encoder), **pe_changes},
                f"{source}: point_encoder",
            )
        elif pe is not None:
            changes["point_encoder"] = pe
        unknown = sorted(set(changes) - {f.name for f in dataclasses.fields(self)})
        if unknown:
            raise ConfigError(f"{source}: unknown field(s) {unknown} for {type(self).__name__}")
        _check_types(type(self), changes, source)
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any], *, source: str = "config") -> ModelConfig:
        """Read a config saved by :meth:`to_dict`; unknown or mistyped fields are named in the error."""
        data = dict(data)
        pe_data = dict(data.pop("point_encoder", {}) or {})
        pe = _build(PointEncoderConfig, pe_data, f"{source}: point_encoder")
        data["point_encoder"] = pe
        return _build(cls, data, source)

    @classmethod
    def from_json(cls, text: str, *, source: str = "config") -> ModelConfig:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise ConfigError(f"{source}: not valid JSON ({e})") from e
        if not isinstance(data, dict):
            raise ConfigError(f"{source}: expected a JSON object, got {type(data).__name__}")
        return cls.from_dict(data, source=source)


def _build(cls: type, data: dict[str, Any], source: str) -> Any:
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{source}: unknown field(s) {unknown} for {cls.__name__}")
    kwargs = {}
    for k, v in data.items():
        kwargs[k] = tuple(v) if isinstance(v, list) else v  # JSON has no tuples
    _check_types(cls, kwargs, source)
    try:
        return cls(**kwargs)
    except TypeError as e:
        raise ConfigError(f"{source}: {e}") from e


def _type_ok(value: Any, hint: Any) -> bool:
    """Whether a JSON value fits a field's annotation (the few kinds the model configs use)."""
    import typing

    origin = typing.get_origin(hint)
    if hint is Any:
        return True
    if origin is Literal:
        return value in typing.get_args(hint)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        return any(_type_ok(value, h) for h in typing.get_args(hint))
    if hint is type(None):
        return value is None
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint is str:
        return isinstance(value, str)
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, tuple):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_type_ok(v, args[0]) for v in value)
        return len(value) == len(args) and all(_type_ok(v, a) for v, a in zip(value, args))
    if dataclasses.is_dataclass(hint):
        return isinstance(value, hint)
    return True  # an annotation this check does not know: left to the dataclass


def _check_types(cls: type, kwargs: dict[str, Any], source: str) -> None:
    """A field given a value of the wrong kind ("width": "wide") is named, not left to fail in arithmetic."""
    import typing

    hints = typing.get_type_hints(cls)
    for k, v in kwargs.items():
        if k in hints and not _type_ok(v, hints[k]):
            raise ConfigError(
                f"{source}: field {k!r} of {cls.__name__} must be {_describe(hints[k])}, got {v!r}"
            )


def _describe(hint: Any) -> str:
    return getattr(hint, "__name__", None) or str(hint).replace("typing.", "")


def _large() -> ModelConfig:
    return ModelConfig()


def _base() -> ModelConfig:
    return ModelConfig(
        name="base",
        point_encoder=PointEncoderConfig(timm_model="eva02_base_patch14_448", width=768, embed_dim=1024),
        width=768,
        n_heads=12,
        n_enc_layers=8,
        n_dec_layers=12,
    )


def _tiny() -> ModelConfig:
    return ModelConfig(
        name="tiny",
        point_encoder=PointEncoderConfig(
            timm_model="eva02_tiny_patch14_224",
            depth=2,
            width=192,
            embed_dim=192,
            num_group=64,
            group_size=16,
            max_points=1024,
            pointnet_dims=(32, 64, 128, 128),
            pos_hidden=64,
            drop_path_rate=0.0,
        ),
        width=128,
        n_heads=4,
        n_enc_layers=2,
        n_dec_layers=2,
        state_hidden=64,
        mlp_size=256,
        attn_pdrop=0.0,
        resid_pdrop=0.0,
        mlp_pdrop=0.0,
    )


def _twin() -> ModelConfig:
    """``tiny`` cut to what trains a twin task on two CPU cores (docs/model.md, "The twin config").

    Each view: 256 points (converted so: the first 256 of the converter's FPS order), 32 groups of 16, one ViT
    block; one observation frame; the clean chunk as the target. Per step this is about 4.5x tiny's samples/s,
    and it trains to far smoother chunks (docs/training.md gives the side-by-side curves)."""
    tiny = _tiny()
    return dataclasses.replace(
        tiny,
        name="twin",
        point_encoder=dataclasses.replace(
            tiny.point_encoder, depth=1, num_group=32, max_points=256, patch_dropout=0.25
        ),
        num_points=256,
        obs_horizon=1,
        noise_samples=4,
        proprio_angles="sincos",
        prediction_type="sample",
    )


CONFIGS = {"large": _large, "base": _base, "tiny": _tiny, "twin": _twin}


def get_config(name: str) -> ModelConfig:
    """The named config: ``large`` (released FP3), ``base`` (FP3-Base, our choice), ``tiny`` (CPU/tests) or
    ``twin`` (tiny cut to train a twin task on two CPU cores)."""
    try:
        return CONFIGS[name]()
    except KeyError:
        raise ConfigError(f"unknown model config {name!r}; known: {sorted(CONFIGS)}") from None

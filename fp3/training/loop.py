"""The training loop behind ``fp3 train`` and ``fp3 finetune``: one process, or many under torchrun.

Per optimiser step: this rank's ``global_batch / world_size`` items in ``accumulation`` micro-batches (DDP
syncs gradients on the last one only), each item noised K times with noise seeded by its stream position, the
mean loss backpropagated, the global gradient norm clipped to 1.0, AdamW, the schedule, EMA. Rank 0 alone logs
and writes checkpoints; all ranks take part in gathering the state (FSDP) and in validation.

:func:`_run` reads as its stages: :func:`_set_up` (checks, model, data, LoRA, resume, DDP/FSDP, optimiser,
loader, sinks), then per step :func:`_train_step`, :func:`_validate` (held-out loss, sensitivities, chunk
quality, action error), :func:`_over_budget` (``--max-minutes``), :func:`_checkpoint`; :func:`_close` at the end.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from fp3.training import chunk_quality as cq
from fp3.training import data as tdata
from fp3.training import state as tstate
from fp3.training.config import TrainConfig, accumulation_steps
from fp3.training.distributed import DistContext, check_config_agreement, shard_fsdp
from fp3.training.errors import ActionRangeError, CheckpointStateError, NonFiniteLossError, TrainingError
from fp3.training.loss import LossModule, item_noise
from robot.progress import Progress

log = logging.getLogger(__name__)

#: stream positions at and above this are reserved for validation noise (never reached by training)
VAL_POSITION_BASE = 1 << 50
#: config fields that may change when resuming (they do not change what a step computes)
RESUME_MAY_CHANGE = (
    "steps",
    "save_every",
    "log_every",
    "val_every",
    "val_batches",
    "action_eval_every",
    "action_eval_items",
    "chunk_seeds",
    "max_grad_norm_warn",
)
#: optimiser fields that may change when resuming: the closing decay's length changes nothing before it starts
RESUME_MAY_CHANGE_OPTIM = ("decay_steps",)


def _resume_identity(identity: dict[str, Any], *, manifest: str) -> dict[str, Any]:
    """The part of a run's config that a resume must keep: ``identity`` less what may change, the manifest
    given as ``manifest`` (its data's digest, or its resolved path for a state saved before digests)."""
    kept = {k: v for k, v in identity.items() if k not in RESUME_MAY_CHANGE}
    kept["optim"] = {k: v for k, v in kept.get("optim", {}).items() if k not in RESUME_MAY_CHANGE_OPTIM}
    kept["manifest"] = manifest
    return kept


@dataclasses.dataclass
class RunResult:
    """What a run did: the last step, the loss of every step it trained (all-reduced), its last checkpoint."""

    step: int
    losses: list[float]
    checkpoint: Path | None
    out: Path
    val: list[dict[str, float]] = dataclasses.field(default_factory=list)
    samples_per_s: float = 0.0
    budget_stop: bool = False
    """whether the run stopped at its ``max_minutes`` budget before ``steps``"""


# ------------------------------------------------------------------------------------------------ building
def resolve_model_config(cfg: TrainConfig, base_cfg: Any = None):
    from fp3.model.config import ModelConfig, get_config

    if base_cfg is not None:
        mc = base_cfg
    elif cfg.model.endswith(".json") or Path(cfg.model).is_file():
        p = Path(cfg.model)
        if p.is_dir():
            p = p / "config.json"
        mc = ModelConfig.from_json(p.read_text(), source=str(p))
    else:
        mc = get_config(cfg.model)
    if cfg.model_overrides:
        try:
            changes = json.loads(cfg.model_overrides)
        except json.JSONDecodeError as e:
            raise ValueError(f"--model-overrides is not a JSON object: {e}") from e
        if not isinstance(changes, dict):
            raise ValueError("--model-overrides must be a JSON object of ModelConfig fields")
        mc = mc.replace(source="--model-overrides", **changes)
    if cfg.noise_samples:
        mc = mc.replace(noise_samples=cfg.noise_samples)
    return mc


def resolve_device(cfg: TrainConfig, ctx: DistContext) -> torch.device:
    if cfg.device != "auto":
        from fp3.model.device import check_device

        return check_device(cfg.device, option="--device")
    if torch.cuda.is_available():
        return torch.device("cuda", ctx.local_rank)
    return torch.device("cpu")


def autocast_for(cfg: TrainConfig, device: torch.device):
    prec = cfg.precision
    if prec == "auto":
        prec = "bf16" if device.type == "cuda" else "fp32"
    if prec == "bf16" and device.type != "cuda":
        raise ValueError("precision bf16 is for CUDA; on CPU training runs in fp32 (precision auto or fp32)")
    if prec == "bf16":
        return lambda: torch.autocast("cuda", dtype=torch.bfloat16)
    return contextlib.nullcontext


def _line_step(line: str) -> int:
    try:
        return int(json.loads(line).get("step", 0))
    except (ValueError, AttributeError):
        return 0


class _Logger:
    """Rank-0 sinks: metrics.jsonl always, TensorBoard and wandb when asked."""

    def __init__(self, cfg: TrainConfig, out: Path, enabled: bool, start_step: int = 0) -> None:
        self.enabled = enabled
        self.tb = None
        self.wandb = None
        if not enabled:
            return
        out.mkdir(parents=True, exist_ok=True)
        metrics = out / "metrics.jsonl"
        if metrics.is_file():
            # a resumed run repeats the steps after its checkpoint: drop their old lines so the curve is one run
            kept = [x for x in metrics.read_text().splitlines() if x.strip() and _line_step(x) <= start_step]
            metrics.write_text("".join(k + "\n" for k in kept))
        self.jsonl = open(out / "metrics.jsonl", "a")  # noqa: SIM115 - open for the whole run, closed in close()
        if cfg.tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                log.warning(
                    "tensorboard is not installed (pip install tensorboard); scalars go to metrics.jsonl only"
                )
            else:
                self.tb = SummaryWriter(str(out / "tensorboard"))
        if cfg.wandb_project:
            try:
                import wandb
            except ImportError as e:
                raise TrainingError("--wandb-project needs the wandb package (pip install wandb)") from e
            self.wandb = wandb.init(project=cfg.wandb_project, config=cfg.to_dict(), dir=str(out))

    def scalars(self, step: int, values: dict[str, float]) -> None:
        if not self.enabled:
            return
        self.jsonl.write(json.dumps({"step": step, **values}) + "\n")
        self.jsonl.flush()
        if self.tb is not None:
            for k, v in values.items():
                self.tb.add_scalar(k, v, step)
        if self.wandb is not None:
            self.wandb.log(values, step=step)

    def close(self) -> None:
        if not self.enabled:
            return
        self.jsonl.close()
        if self.tb is not None:
            self.tb.close()
        if self.wandb is not None:
            self.wandb.finish()


# ------------------------------------------------------------------------------------------------ the run
def run_training(
    cfg: TrainConfig,
    *,
    base: str = "",
    allow_pickle: bool = False,
    stop_after: int | None = None,
) -> RunResult:
    """Train as ``cfg`` says; ``base`` is the checkpoint to start from (ours or the released layout).

    With ``cfg.lora`` set, the base is frozen and only adapters (and ``lora.train_modules``) train; without a
    base the LoRA run starts from a fresh (or Uni3D-initialised) model, written once to ``<out>/base`` so the
    adapters have a base to name. ``stop_after`` ends this invocation after that many steps (a test hook that
    stands for a run killed after a checkpoint). Under torchrun every rank calls this.
    """
    ctx = DistContext.from_env()
    try:
        return _run(cfg, ctx, base=base, allow_pickle=allow_pickle, stop_after=stop_after)
    finally:
        ctx.close()


@dataclasses.dataclass(eq=False)
class _Run:
    """What the stages of one invocation share: built by :func:`_set_up`, advanced by :func:`_train_step`."""

    cfg: TrainConfig
    ctx: DistContext
    out: Path
    device: torch.device
    autocast: Any
    micro: int
    accum: int
    mc: Any
    model: nn.Module
    wrapped: nn.Module
    train_ds: Any
    val_ds: Any
    mstats: Any
    lora_meta: Any
    optimizer: torch.optim.Optimizer
    scheduler: Any
    ema: Any
    sampler: Any
    collate: Any
    params: list[nn.Parameter]
    logger: _Logger
    bar: Progress
    start_step: int
    end_step: int
    loader_iter: Any = None
    """the training loader's iterator"""
    losses: list[float] = dataclasses.field(default_factory=list)
    vals: list[dict[str, float]] = dataclasses.field(default_factory=list)
    last_ckpt: Path | None = None
    t_start: float = 0.0
    t_window: float = 0.0
    """start of the window the samples/s figure is measured over (reset at each train log)"""
    n_window: int = 0
    data_sha256: str = ""
    """the training data's digest (``fp3.training.state.data_digest``), saved with each checkpoint"""


def _run(
    cfg: TrainConfig, ctx: DistContext, *, base: str, allow_pickle: bool, stop_after: int | None
) -> RunResult:
    """The stages: set up; then per step train, validate (every ``val_every``), check the budget, checkpoint
    (every ``save_every``, at the end, and at a budget stop) and stop at the budget; at last close the sinks."""
    run = _set_up(cfg, ctx, base=base, allow_pickle=allow_pickle, stop_after=stop_after)
    finished = budget_stop = False
    try:
        for step in range(run.start_step, run.end_step):
            done = _train_step(run, step)
            if _validation_due(run, done):
                _validate(run, done)
            out_of_time = _over_budget(cfg, ctx, run.t_start, run.device)
            if _checkpoint_due(run, done) or out_of_time:
                run.last_ckpt = _checkpoint(run, done)
            if out_of_time:
                budget_stop = True
                _say_budget_stop(run, done)
                break
        finished = True
    finally:
        _close(run, finished=finished, budget_stop=budget_stop)
    elapsed = time.perf_counter() - run.t_start
    n_steps = len(run.losses)
    return RunResult(
        step=run.start_step + n_steps,
        losses=run.losses,
        checkpoint=run.last_ckpt,
        out=run.out,
        val=run.vals,
        samples_per_s=n_steps * cfg.global_batch / elapsed if elapsed > 0 else 0.0,
        budget_stop=budget_stop,
    )


# ------------------------------------------------------------------------------------------------ set-up
def _set_up(
    cfg: TrainConfig, ctx: DistContext, *, base: str, allow_pickle: bool, stop_after: int | None
) -> _Run:
    """Everything before the first step, in the order that fixes the RNG draws: the checks, the model (initial
    weights from ``cfg.seed``), the data, LoRA, the resumed weights, DDP/FSDP, the optimiser with the resumed
    optimiser, schedule, EMA and RNG states (or the per-rank seeds), the loader, the sinks."""
    out = Path(cfg.out)
    device, autocast, micro, accum = _check_run(cfg, ctx, out, base=base)
    model, mc, base_stats, base_layout = _build_model(cfg, base=base, allow_pickle=allow_pickle)
    train_ds, val_ds = _datasets(cfg, mc, base_stats)
    mstats = train_ds.stats
    lora_meta = None
    if cfg.lora is not None:
        lora_meta = _add_lora(cfg, ctx, out, model, mstats, base=base, base_layout=base_layout)
    last, resume_state = _resume_weights(cfg, ctx, out, model)
    start_step = 0 if resume_state is None else int(resume_state["step"])
    model.to(device)
    wrapped = _wrap(cfg, ctx, model, device)
    optimizer, scheduler, ema = _optimiser(cfg, ctx, model, wrapped, device, last, resume_state)
    sampler, collate, loader = _loader(cfg, ctx, mc, train_ds, micro, device, start_step)
    run = _Run(
        cfg=cfg,
        ctx=ctx,
        out=out,
        device=device,
        autocast=autocast,
        micro=micro,
        accum=accum,
        mc=mc,
        model=model,
        wrapped=wrapped,
        train_ds=train_ds,
        val_ds=val_ds,
        mstats=mstats,
        lora_meta=lora_meta,
        optimizer=optimizer,
        scheduler=scheduler,
        ema=ema,
        sampler=sampler,
        collate=collate,
        params=[p for p in wrapped.parameters() if p.requires_grad],
        data_sha256=tstate.data_digest(cfg.manifest) if ctx.is_main else "",
        logger=_Logger(cfg, out, ctx.is_main, start_step),
        bar=Progress(
            label="finetune" if cfg.lora else "train",
            total=cfg.steps,
            unit="steps",
            enabled=ctx.is_main and cfg.progress,
            initial=start_step,
        ),
        start_step=start_step,
        end_step=cfg.steps if stop_after is None else min(cfg.steps, start_step + stop_after),
    )
    run.t_start = time.perf_counter()
    run.t_window = time.perf_counter()
    run.loader_iter = iter(loader)
    return run


def _check_run(cfg: TrainConfig, ctx: DistContext, out: Path, *, base: str):
    """The checks before any work, and what they settle: (device, autocast, micro-batch, accumulation).

    An earlier run in ``out`` is continued (--resume) or replaced (--overwrite), never mixed in; the ranks
    agree on the config; the manifest's files exist and it has a training split."""
    from fp3.data.dataset import select_entries
    from fp3.training import state as tstate

    tstate.check_out(out, resume=cfg.resume, overwrite=cfg.overwrite)
    device = resolve_device(cfg, ctx)
    if device.type == "cpu":
        from fp3.training.threads import set_cpu_threads

        set_cpu_threads(cfg.threads)
    autocast = autocast_for(cfg, device)
    micro, accum = accumulation_steps(cfg.global_batch, ctx.world_size, cfg.micro_batch)
    if cfg.distributed == "fsdp" and cfg.ema:
        raise TrainingError(
            "EMA with FSDP is not implemented (the averages would be sharded); use DDP or turn EMA off"
        )
    check_config_agreement(ctx, {**cfg.identity(), "base": base, "world_size": ctx.world_size})
    if cfg.overwrite and ctx.is_main:
        gone = tstate.clear_run(out)
        if gone:
            log.warning("--overwrite: deleted the earlier run's %s in %s", ", ".join(gone), out)
    ctx.barrier()
    # fail on a bad manifest before building (or loading) a model: every listed file, and a training split
    select_entries(cfg.manifest, "all")
    select_entries(cfg.manifest, "train")
    return device, autocast, micro, accum


def _build_model(cfg: TrainConfig, *, base: str, allow_pickle: bool):
    """(model, its config, the base's stats or None, the base's layout): fresh from ``cfg.seed`` (the same
    initial weights on every rank) or the base's weights, then the Uni3D encoders when asked."""
    from fp3.model.checkpoint import load_uni3d_into
    from fp3.model.model import FP3Model
    from fp3.training import lora as tlora

    torch.manual_seed(cfg.seed)
    base_stats = None
    base_layout = ""
    if base:
        # a released .pth carries no architecture: it is read with --model's config (large by default)
        hint = (
            resolve_model_config(cfg)
            if Path(base).is_file() and Path(base).suffix != ".safetensors"
            else None
        )
        base_model, base_stats, base_layout = tlora.load_base(base, config=hint, allow_pickle=allow_pickle)
        mc = resolve_model_config(cfg, base_model.cfg)
        if mc == base_model.cfg:
            model = base_model
        else:  # non-architectural changes (K, dropouts): rebuild, then take the base's weights strictly
            model = FP3Model(mc)
            model.load_state_dict(base_model.state_dict(), strict=True)
            del base_model
    else:
        mc = resolve_model_config(cfg)
        model = FP3Model(mc)
    if cfg.init_uni3d:
        load_uni3d_into(model, cfg.init_uni3d, allow_pickle=allow_pickle)
    return model, mc, base_stats, base_layout


def _datasets(cfg: TrainConfig, mc: Any, base_stats: Any):
    """(training set, held-out set or None): the normalisation from the training data or the base."""
    from fp3.data.dataset import DatasetConfig, FP3Dataset
    from fp3.data.errors import EmptySplitError

    if cfg.stats == "base":
        if base_stats is None:
            raise TrainingError("stats 'base' needs a base checkpoint with normalisation stats")
        stats = base_stats
    else:
        stats = None
    ds_cfg = DatasetConfig(obs_horizon=mc.obs_horizon, pred_horizon=mc.pred_horizon, roles=tuple(mc.views))
    train_ds = FP3Dataset(cfg.manifest, split="train", stats=stats, config=ds_cfg)
    tdata.check_action_range(train_ds)
    try:
        val_ds = FP3Dataset(cfg.manifest, split="val", stats=train_ds.stats, config=ds_cfg)
    except EmptySplitError:
        val_ds = None
    return train_ds, val_ds


def _add_lora(
    cfg: TrainConfig,
    ctx: DistContext,
    out: Path,
    model: nn.Module,
    stats: Any,
    *,
    base: str,
    base_layout: str,
):
    """Inject the adapters; returns their metadata. Without a base, the fresh weights are written once to
    ``<out>/base`` so the adapters have a base to name."""
    from fp3.model.checkpoint import save_checkpoint
    from fp3.training import lora as tlora
    from fp3.training import state as tstate

    base_hint = str(Path(base).resolve()) if base else ""
    if not base:
        base_dir = out / "base"
        if ctx.is_main and not (base_dir / "model.safetensors").is_file():
            t = tstate.tmp_dir(out, 0)
            save_checkpoint(t, model, stats, extra={"note": "initial weights of a LoRA run without a base"})
            tstate.commit(t, base_dir)
            (out / "LATEST").unlink(missing_ok=True)
        ctx.barrier()
        base_hint, base_layout = str(base_dir.resolve()), "ours"
    base_hash = tlora.state_dict_hash(model)
    targets = tlora.apply_lora(model, cfg.lora)
    return tlora.AdapterMeta(
        base_sha256=base_hash,
        base_hint=base_hint,
        base_layout=base_layout,
        lora=dataclasses.asdict(cfg.lora),
        targets=targets,
    )


def _resume_weights(cfg: TrainConfig, ctx: DistContext, out: Path, model: nn.Module):
    """With --resume: (the newest checkpoint, its training state) after loading its weights into ``model``
    (a changed config is refused, naming the fields); (None, None) otherwise or when there is none yet."""
    from fp3.training import lora as tlora
    from fp3.training import state as tstate

    if not cfg.resume:
        return None, None
    last = tstate.latest_checkpoint(out)
    if last is None:
        log.info("--resume: no checkpoint in %s yet; starting at step 0", out)
        return None, None
    resume_state = tstate.load_training_state(last)
    saved_identity = json.loads(resume_state["train_config"])
    if "data_sha256" in resume_state:
        saved_manifest = f"data sha256 {resume_state['data_sha256']}"
        now_manifest = f"data sha256 {tstate.data_digest(cfg.manifest)}"
    else:  # saved before digests: the same file, however it is named
        saved_manifest = str(Path(saved_identity.get("manifest", "")).resolve())
        now_manifest = str(Path(cfg.manifest).resolve())
    saved = _resume_identity(saved_identity, manifest=saved_manifest)
    now = _resume_identity(json.loads(json.dumps(cfg.identity())), manifest=now_manifest)
    if saved != now:
        raise CheckpointStateError(
            f"{last}: resuming with a different config ({tstate.describe_mismatch(saved, now)})"
        )
    if int(resume_state["world_size"]) != ctx.world_size and ctx.world_size > 1:
        log.warning(
            "resuming a %s-process run on %s processes: same batches, RNG of rank 0 reused",
            resume_state["world_size"],
            ctx.world_size,
        )
    from safetensors.torch import load_file

    if cfg.lora is not None:
        tlora.load_adapter_state(model, load_file(str(last / tlora.ADAPTER_WEIGHTS)), source=str(last))
    else:
        model.load_state_dict(load_file(str(last / "model.safetensors")), strict=True)
    if ctx.is_main:
        log.info("resumed from %s at step %d", last, int(resume_state["step"]))
    return last, resume_state


def _wrap(cfg: TrainConfig, ctx: DistContext, model: nn.Module, device: torch.device) -> nn.Module:
    """The loss module, in DDP or FSDP under torchrun."""
    loss_module = LossModule(model)
    if ctx.active and cfg.distributed == "ddp":
        from torch.nn.parallel import DistributedDataParallel as DDP

        return DDP(loss_module, device_ids=[device.index] if device.type == "cuda" else None)
    if ctx.active and cfg.distributed == "fsdp":
        return shard_fsdp(loss_module)
    return loss_module


def _optimiser(
    cfg: TrainConfig,
    ctx: DistContext,
    model: nn.Module,
    wrapped: nn.Module,
    device: torch.device,
    last: Path | None,
    resume_state: dict | None,
):
    """(optimiser, schedule, EMA or None), restored from a resumed run's state with its RNG, or, for a new
    run, the per-rank seeds of dropout and augmentation."""
    from fp3.training import state as tstate
    from fp3.training.optim import EMA, build_optimizer, build_scheduler

    optimizer = build_optimizer(
        wrapped.module.model if isinstance(wrapped, nn.parallel.DistributedDataParallel) else model, cfg.optim
    )
    scheduler = build_scheduler(optimizer, cfg.optim, cfg.steps)
    ema = EMA(model, power=cfg.ema_power, max_decay=cfg.ema_max_decay) if cfg.ema else None
    if resume_state is None:
        torch.manual_seed(cfg.seed * 7919 + ctx.rank + 1)  # dropout / augmentation differ per rank
        np.random.seed((cfg.seed * 7919 + ctx.rank + 1) % 2**32)
        return optimizer, scheduler, ema
    assert last is not None
    _load_optimizer(optimizer, resume_state["optimizer"], wrapped, cfg)
    scheduler.load_state_dict(resume_state["scheduler"])
    # recompute the current lr from this run's schedule (``steps`` may have changed; same value otherwise)
    for group, base_lr, lam in zip(optimizer.param_groups, scheduler.base_lrs, scheduler.lr_lambdas):
        group["lr"] = base_lr * lam(scheduler.last_epoch)
    scheduler._last_lr = [g["lr"] for g in optimizer.param_groups]
    if ema is not None:
        from safetensors.torch import load_file

        ema.load_state_dict(
            {"shadow": load_file(str(last / tstate.EMA_FILE)), "updates": int(resume_state["ema_updates"])}
        )
    rngs = resume_state["rng"]
    tstate.set_rng_state(rngs[ctx.rank] if ctx.rank < len(rngs) else rngs[0], device)
    return optimizer, scheduler, ema


def _loader(
    cfg: TrainConfig,
    ctx: DistContext,
    mc: Any,
    train_ds: Any,
    micro: int,
    device: torch.device,
    start_step: int,
):
    """(sampler, collate, loader): this rank's slice of each step's global batch, from ``start_step`` on."""
    from torch.utils.data import DataLoader

    from fp3.training.sampler import GlobalBatchSampler

    sampler = GlobalBatchSampler(
        len(train_ds),
        global_batch=cfg.global_batch,
        rank=ctx.rank,
        world_size=ctx.world_size,
        seed=cfg.seed,
        start_step=start_step,
        total_steps=cfg.steps,
    )
    collate = tdata.make_collate(mc.views)
    loader = DataLoader(
        train_ds,
        batch_size=micro,
        sampler=sampler,
        collate_fn=collate,
        num_workers=cfg.num_workers,
        pin_memory=device.type == "cuda",
        drop_last=False,
        # its own generator: worker seeds must not draw from the global RNG (that would break exact resume)
        generator=torch.Generator().manual_seed(cfg.seed + start_step),
    )
    return sampler, collate, loader


# ------------------------------------------------------------------------------------------------ step
def _train_step(run: _Run, step: int) -> int:
    """Optimiser step ``step``: this rank's micro-batches (gradients synced on the last), the loss averaged
    over ranks and checked for NaN/inf, clipping, AdamW, the schedule, EMA; then the progress line and the
    train scalars. Returns the number of steps done."""
    from fp3.training import lora as tlora

    cfg, ctx = run.cfg, run.ctx
    tlora.set_train_mode(run.model, cfg.lora)
    positions = run.sampler.stream_positions(step)
    run.optimizer.zero_grad(set_to_none=True)
    loss_sum = torch.zeros((), device=run.device)
    batches = []
    for a in range(run.accum):
        batch = next(run.loader_iter)
        batches.append(batch)
        loss_sum += _micro_step(run, step, a, batch, positions[a * run.micro : (a + 1) * run.micro])
    step_loss = float(ctx.mean(loss_sum / run.accum))
    if not math.isfinite(step_loss):
        raise _non_finite(step, step_loss, batches, run.train_ds, run.model, run.mstats, run.out, ctx)
    gnorm = torch.nn.utils.clip_grad_norm_(
        run.params, cfg.optim.grad_clip if cfg.optim.grad_clip > 0 else float("inf")
    )
    gnorm = float(gnorm.full_tensor() if hasattr(gnorm, "full_tensor") else gnorm)
    if cfg.max_grad_norm_warn and gnorm > cfg.max_grad_norm_warn and ctx.is_main:
        log.warning("step %d: gradient norm %.3g before clipping", step + 1, gnorm)
    lr = run.scheduler.get_last_lr()[0]
    run.optimizer.step()
    run.scheduler.step()
    if run.ema is not None:
        run.ema.update(run.model)
    done = step + 1
    _log_step(run, done, step_loss, lr, gnorm)
    return done


def _micro_step(run: _Run, step: int, a: int, batch: dict[str, Any], positions) -> torch.Tensor:
    """Forward and backward of micro-batch ``a`` of ``step`` with its items' noise; returns its loss."""
    cfg, mc, wrapped = run.cfg, run.mc, run.wrapped
    noise, t = item_noise(
        positions,
        seed=cfg.seed,
        k=mc.noise_samples,
        pred_horizon=mc.pred_horizon,
        action_dim=mc.action_dim,
        num_train_timesteps=mc.num_train_timesteps,
    )
    acts = batch["actions"]
    if bool((acts.abs() > 1.0 + 1e-6).any()):
        i = int((acts.abs() > 1.0 + 1e-6).flatten(1).any(1).nonzero()[0, 0])
        raise ActionRangeError(
            f"step {step}: the normalised action of {run.train_ds.paths[batch['episode'][i]]}@{batch['step'][i]} is outside [-1, 1]"
        )
    b = tdata.to_device(batch, run.device)
    last = a == run.accum - 1
    sync = contextlib.nullcontext()
    if not last and hasattr(wrapped, "no_sync"):
        sync = wrapped.no_sync()
    elif not last and hasattr(wrapped, "set_requires_gradient_sync"):
        wrapped.set_requires_gradient_sync(False)
    if last and hasattr(wrapped, "set_requires_gradient_sync"):
        wrapped.set_requires_gradient_sync(True)
    with sync:
        with run.autocast():
            loss = wrapped(b, noise.to(run.device), t.to(run.device))
        (loss / run.accum).backward()
    return loss.detach().float()


def _log_step(run: _Run, done: int, step_loss: float, lr: float, gnorm: float) -> None:
    """The step's loss kept, the progress line, and every ``log_every`` steps the train scalars."""
    cfg = run.cfg
    run.losses.append(step_loss)
    run.n_window += cfg.global_batch
    rate = run.n_window / max(1e-9, time.perf_counter() - run.t_window)
    run.bar.update(1, note=f"loss {step_loss:.4f}, lr {lr:.2e}, {rate:.1f} samples/s")
    if done % cfg.log_every == 0 or done == run.end_step:
        rate = run.n_window / max(1e-9, time.perf_counter() - run.t_window)
        run.logger.scalars(
            done,
            {"train/loss": step_loss, "train/lr": lr, "train/grad_norm": gnorm, "train/samples_per_s": rate},
        )
        run.t_window, run.n_window = time.perf_counter(), 0


# ------------------------------------------------------------------------------------------------ validate
def _validation_due(run: _Run, done: int) -> bool:
    return run.val_ds is not None and bool(run.cfg.val_every) and done % run.cfg.val_every == 0


def _validate(run: _Run, done: int) -> None:
    """The held-out figures of step ``done``: the loss and the sensitivities; the chunk quality (each figure
    beside the demos'); every ``action_eval_every`` steps the action error. Logged, and said in one line."""
    cfg, ctx = run.cfg, run.ctx
    held_out = (run.wrapped, run.model, run.val_ds, cfg, run.mc)
    v = validation_loss(*held_out, run.micro, run.device, run.autocast, run.collate)
    chunks = None
    if cfg.chunk_seeds:
        chunks = _held_out_chunks(*held_out, run.device, run.autocast, run.collate, seeds=cfg.chunk_seeds)
    if cfg.action_eval_every and done % cfg.action_eval_every == 0:
        if chunks is None:
            chunks = _held_out_chunks(*held_out, run.device, run.autocast, run.collate, seeds=1)
        v.update(_action_figures(chunks[0][0], chunks[1], run.val_ds.stats, run.mc))
    if cfg.chunk_seeds:
        assert chunks is not None
        v.update(_chunk_figures(*chunks, run.val_ds.stats, run.mc))
    run.vals.append({"step": done, **v})
    run.logger.scalars(done, v)
    if ctx.is_main:
        log.info("step %d: %s", done, cq.describe(v))
        if v.get("val/cloud_sensitivity", 1.0) < BLIND_SENSITIVITY:
            log.warning(
                "step %d: the policy is blind to its point clouds: the held-out loss rises only "
                "%.2f%% when each window gets another window's clouds (proprio shuffled: %+.2f%%)",
                done,
                100 * v["val/cloud_sensitivity"],
                100 * v.get("val/proprio_sensitivity", 0.0),
            )


# ------------------------------------------------------------------------------------------------ checkpoint
def _checkpoint_due(run: _Run, done: int) -> bool:
    return done % run.cfg.save_every == 0 or done == run.cfg.steps or done == run.end_step


def _checkpoint(run: _Run, done: int) -> Path:
    return save_training_checkpoint(
        run.out,
        done,
        cfg=run.cfg,
        ctx=run.ctx,
        model=run.model,
        wrapped=run.wrapped,
        optimizer=run.optimizer,
        scheduler=run.scheduler,
        ema=run.ema,
        stats=run.mstats,
        lora_meta=run.lora_meta,
        device=run.device,
        perception=run.train_ds.perception,
        data_sha256=run.data_sha256,
    )


# ------------------------------------------------------------------------------------------------ budget stop
def _over_budget(cfg: TrainConfig, ctx: DistContext, t_start: float, device: torch.device) -> bool:
    """Whether this invocation's ``max_minutes`` are spent; under torchrun every rank takes rank 0's word, so
    all stop on the same step."""
    if not cfg.max_minutes:
        return False
    over = time.perf_counter() - t_start >= 60.0 * cfg.max_minutes
    if ctx.active:
        flag = torch.tensor(1.0 if over and ctx.is_main else 0.0, device=device)
        return float(ctx.mean(flag)) > 0
    return over


def _say_budget_stop(run: _Run, done: int) -> None:
    if run.ctx.is_main:
        log.info(
            "stopped at step %d: the %g-minute budget (--max-minutes) is spent; --resume continues",
            done,
            run.cfg.max_minutes,
        )


def _close(run: _Run, *, finished: bool, budget_stop: bool) -> None:
    """The summary line (how many steps, why it stopped, the last loss) and the sinks closed."""
    last = f", last loss {run.losses[-1]:.4f}" if run.losses else ""
    ran = run.bar.done - run.start_step
    how = ("step" if ran == 1 else "steps") + (
        ", then stopped at the --max-minutes budget" if budget_stop else "" if finished else ", then stopped"
    )
    run.bar.close(f"{ran} {how} (at {run.bar.done}/{run.cfg.steps}){last}")
    run.logger.close()


# ------------------------------------------------------------------------------------------------ pieces
def _optimizer_state(optimizer: torch.optim.Optimizer, wrapped: nn.Module, cfg: TrainConfig) -> dict:
    if cfg.distributed == "fsdp" and torch.distributed.is_initialized():
        from torch.distributed.checkpoint.state_dict import StateDictOptions, get_optimizer_state_dict

        return get_optimizer_state_dict(
            wrapped, optimizer, options=StateDictOptions(full_state_dict=True, cpu_offload=True)
        )
    return optimizer.state_dict()


def _load_optimizer(
    optimizer: torch.optim.Optimizer, state: dict, wrapped: nn.Module, cfg: TrainConfig
) -> None:
    if cfg.distributed == "fsdp" and torch.distributed.is_initialized():
        from torch.distributed.checkpoint.state_dict import StateDictOptions, set_optimizer_state_dict

        set_optimizer_state_dict(wrapped, optimizer, state, options=StateDictOptions(full_state_dict=True))
        return
    try:
        optimizer.load_state_dict(state)
    except (ValueError, KeyError) as e:
        raise CheckpointStateError(f"the checkpoint's optimiser state does not fit this model ({e})") from e


def _model_state(model: nn.Module, wrapped: nn.Module, cfg: TrainConfig) -> dict[str, torch.Tensor]:
    if cfg.distributed == "fsdp" and torch.distributed.is_initialized():
        from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict

        sd = get_model_state_dict(wrapped, options=StateDictOptions(full_state_dict=True, cpu_offload=True))
        return {k[len("model.") :]: v for k, v in sd.items()}
    return {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}


def save_training_checkpoint(
    out: Path,
    step: int,
    *,
    cfg: TrainConfig,
    ctx: DistContext,
    model: nn.Module,
    wrapped: nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
    ema: Any,
    stats: Any,
    lora_meta: Any,
    device: torch.device,
    perception: dict[str, Any] | None = None,
    data_sha256: str = "",
) -> Path:
    """Write the checkpoint of ``step`` atomically (rank 0 writes; every rank gathers state and its RNG).

    ``perception``: the point-cloud settings the training data was converted with, kept in ``extra.json`` so
    that ``fp3 run`` / ``fp3 eval`` make the robot's clouds the same way. ``data_sha256``: the training
    data's digest, which a resume compares (none: the resume compares the manifest's resolved path)."""
    from safetensors.torch import save_file

    from fp3.model.checkpoint import save_checkpoint
    from fp3.training import lora as tlora
    from fp3.training import state as tstate

    rngs = ctx.all_gather_object(tstate.rng_state(device))
    opt_state = _optimizer_state(optimizer, wrapped, cfg)
    full_sd = _model_state(model, wrapped, cfg) if cfg.lora is None else None
    root = tstate.checkpoint_root(out)
    final = root / tstate.step_dir_name(step)
    if ctx.is_main:
        tmp = tstate.tmp_dir(root, step)
        extra = {"step": step, "train_config": cfg.to_dict(), "perception": perception}
        if cfg.lora is None:
            assert full_sd is not None
            save_checkpoint(tmp, model, stats, extra=extra, state_dict=full_sd)  # type: ignore[arg-type]
        else:
            meta = dataclasses.replace(lora_meta, step=step)
            tlora.save_adapter(tmp, model, meta, stats=stats, extra=extra)
        if ema is not None:
            save_file(ema.state_dict()["shadow"], str(tmp / tstate.EMA_FILE))
        torch.save(
            {
                "step": step,
                "optimizer": opt_state,
                "scheduler": scheduler.state_dict(),
                "ema_updates": ema.updates if ema is not None else 0,
                "rng": rngs,
                "world_size": ctx.world_size,
                "train_config": json.dumps(cfg.identity(), sort_keys=True),
                **({"data_sha256": data_sha256} if data_sha256 else {}),
                "sampler": {"step": step, "seed": cfg.seed, "global_batch": cfg.global_batch},
            },
            tmp / tstate.STATE_FILE,
        )
        tstate.commit(tmp, final)
        tstate.prune(out, cfg.keep_last, newest=final)
    ctx.barrier()
    return final


def _reshard(wrapped: nn.Module) -> None:
    """FSDP2 leaves the root unsharded after a no-grad forward; the optimiser's state dict needs the shards back."""
    if hasattr(wrapped, "reshard"):
        wrapped.reshard()


def _val_items(n_val: int, n_items: int) -> list[int]:
    return cq.held_out_windows(n_val, n_items)


#: a held-out loss that rises less than this (relative) when the clouds are shuffled across items: a blind policy
BLIND_SENSITIVITY = 0.02


def _rolled(batch: dict[str, Any], key: str) -> dict[str, Any]:
    """``batch`` with ``key`` taken from the next item (item b gets item b+1's, the last the first's)."""
    return {**batch, key: torch.roll(batch[key], 1, dims=0)}


@torch.no_grad()
def validation_loss(
    wrapped, model, val_ds, cfg: TrainConfig, mc, micro: int, device, autocast, collate
) -> dict[str, float]:
    """Held-out loss on fixed windows with fixed noise (eval mode: no dropout or augmentation), and how much it
    rises when each item is given another item's clouds (or proprio) with everything else kept: a policy that
    does not look at its clouds loses nothing when they are shuffled.

    Returns ``val/loss``, ``val/loss_clouds_shuffled``, ``val/cloud_sensitivity`` (relative rise),
    ``val/loss_proprio_shuffled`` and ``val/proprio_sensitivity``. Chunks of one item are not shuffled.
    """
    idx = _val_items(len(val_ds), cfg.val_batches * micro)
    model.eval()
    # the loss over the shuffled chunks alone is the baseline of the sensitivities (a 1-item chunk is not shuffled)
    sums = {"loss": 0.0, "loss_of_shuffled": 0.0, "clouds": 0.0, "proprio": 0.0}
    n = n_shuffled = 0
    try:
        for s in range(0, len(idx), micro):
            chunk = idx[s : s + micro]
            batch = tdata_to(collate([val_ds[i] for i in chunk]), device)
            noise, t = item_noise(
                [VAL_POSITION_BASE + i for i in chunk],
                seed=cfg.seed,
                k=mc.noise_samples,
                pred_horizon=mc.pred_horizon,
                action_dim=mc.action_dim,
                num_train_timesteps=mc.num_train_timesteps,
            )
            noise, t = noise.to(device), t.to(device)
            with autocast():
                loss = float(wrapped(batch, noise, t))
                sums["loss"] += loss * len(chunk)
                n += len(chunk)
                if len(chunk) > 1:
                    sums["clouds"] += float(wrapped(_rolled(batch, "point_clouds"), noise, t)) * len(chunk)
                    sums["proprio"] += float(wrapped(_rolled(batch, "proprio"), noise, t)) * len(chunk)
                    n_shuffled += len(chunk)
                    sums["loss_of_shuffled"] += loss * len(chunk)
    finally:
        _reshard(wrapped)
        model.train()
    out = {"val/loss": sums["loss"] / max(1, n)}
    if n_shuffled:
        base = sums["loss_of_shuffled"] / n_shuffled
        for key in ("clouds", "proprio"):
            shuffled = sums[key] / n_shuffled
            out[f"val/loss_{key}_shuffled"] = shuffled
            out[f"val/{key.removesuffix('s')}_sensitivity"] = shuffled / base - 1.0 if base > 0 else 0.0
    return out


def action_error(wrapped, model, val_ds, cfg: TrainConfig, mc, device, autocast, collate) -> dict[str, float]:
    """DDIM-sampled chunks on held-out windows vs the recorded actions, over the executed steps
    (To-1 .. To-1+Ta-1): mean position error (mm, base frame), mean 6D-rotation L2, mean gripper error."""
    pred, gt = _held_out_chunks(wrapped, model, val_ds, cfg, mc, device, autocast, collate, seeds=1)
    return _action_figures(pred[0], gt, val_ds.stats, mc)


def _held_out_chunks(
    wrapped, model, val_ds, cfg: TrainConfig, mc, device, autocast, collate, *, seeds: int
) -> tuple[np.ndarray, np.ndarray]:
    """(DDIM chunks (S, B, Tp, A), recorded windows (B, Tp, A)), normalised, of the ``action_eval_items``
    held-out windows in eval mode, seed s's noise fixed (:func:`fp3.training.chunk_quality.seed_noise`; seed 0
    is the action error's)."""

    def sample(batch, noise):
        with autocast():
            return wrapped(batch, noise, None, sample=True)

    model.eval()
    try:
        return cq.held_out_chunks(
            sample,
            val_ds,
            pred_horizon=mc.pred_horizon,
            action_dim=mc.action_dim,
            items=cfg.action_eval_items,
            seeds=seeds,
            seed=cfg.seed,
            collate=collate,
            device=device,
        )
    finally:
        _reshard(wrapped)
        model.train()


def _action_figures(pred: np.ndarray, truth: np.ndarray, stats, mc) -> dict[str, float]:
    """``val/action_*`` of normalised chunks (B, Tp, A) against the recorded ones, over the executed steps."""
    ex = cq.executed_steps(mc.obs_horizon, mc.action_horizon)
    p = stats.unnormalize_action(pred)[:, ex]
    gt = stats.unnormalize_action(truth)[:, ex]
    return {
        "val/action_pos_err_mm": float(cq.step_distances(p, gt).mean() * 1000),
        "val/action_rot6d_err": float(np.linalg.norm(p[..., 3:9] - gt[..., 3:9], axis=-1).mean()),
        "val/action_gripper_err": float(np.abs(p[..., 9] - gt[..., 9]).mean()),
    }


def _chunk_figures(pred: np.ndarray, truth: np.ndarray, stats, mc) -> dict[str, float]:
    """``val/chunk_*`` (and each ``_demos``) of normalised chunks (S, B, Tp, A) against the recorded ones."""
    figures = cq.chunk_quality(
        stats.unnormalize_action(pred),
        stats.unnormalize_action(truth),
        obs_horizon=mc.obs_horizon,
        action_horizon=mc.action_horizon,
    )
    return {f"val/{k}": x for k, x in figures.items()}


def tdata_to(batch, device):
    from fp3.training.data import to_device

    return to_device(batch, device)


def _non_finite(
    step, value, batches, train_ds, model, stats, out: Path, ctx: DistContext
) -> NonFiniteLossError:
    """Save the batch (and, on rank 0, the weights before this step) under <out>/debug and build the error."""
    from fp3.model.checkpoint import save_checkpoint
    from fp3.training.data import describe_items

    dbg = out / "debug" / f"nonfinite_step_{step + 1:08d}"
    dbg.mkdir(parents=True, exist_ok=True)
    torch.save(
        {"step": step + 1, "loss": value, "batches": [{k: v for k, v in b.items()} for b in batches]},
        dbg / f"batch_rank{ctx.rank}.pt",
    )
    if ctx.is_main:
        save_checkpoint(
            dbg / "weights", model, stats, extra={"note": f"weights before the step whose loss was {value}"}
        )  # type: ignore[arg-type]
    items = "; ".join(describe_items(train_ds, b) for b in batches)
    return NonFiniteLossError(
        f"step {step + 1}: the loss is {value} (not finite); stopped. The batch on rank {ctx.rank} was: {items}. "
        f"Saved the batch and the weights before this step in {dbg}; the last good checkpoint is untouched."
    )

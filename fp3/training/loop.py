"""The training loop behind ``fp3 train`` and ``fp3 finetune``: one process, or many under torchrun.

Per optimiser step: this rank's ``global_batch / world_size`` items in ``accumulation`` micro-batches (DDP
syncs gradients on the last one only), each item noised K times with noise seeded by its stream position, the
mean loss backpropagated, the global gradient norm clipped to 1.0, AdamW, the cosine schedule, EMA. Rank 0
alone logs and writes checkpoints; all ranks take part in gathering the state (FSDP) and in validation.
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
    "max_grad_norm_warn",
)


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


def _run(
    cfg: TrainConfig, ctx: DistContext, *, base: str, allow_pickle: bool, stop_after: int | None
) -> RunResult:
    from fp3.data.dataset import DatasetConfig, FP3Dataset, select_entries
    from fp3.data.errors import EmptySplitError
    from fp3.model.checkpoint import load_uni3d_into, save_checkpoint
    from fp3.model.model import FP3Model
    from fp3.training import data as tdata
    from fp3.training import lora as tlora
    from fp3.training import state as tstate
    from fp3.training.optim import EMA, build_optimizer, build_scheduler

    out = Path(cfg.out)
    # before any work: an earlier run in out is continued (--resume) or replaced (--overwrite), never mixed in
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

    # ---------------------------------------------------------------------------------- data
    # fail on a bad manifest before building (or loading) a model: every listed file, and a training split
    select_entries(cfg.manifest, "all")
    select_entries(cfg.manifest, "train")

    # ---------------------------------------------------------------------------------- model
    torch.manual_seed(cfg.seed)  # the same initial weights on every rank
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
    mstats = train_ds.stats

    lora_meta = None
    if cfg.lora is not None:
        base_hint = str(Path(base).resolve()) if base else ""
        if not base:
            base_dir = out / "base"
            if ctx.is_main and not (base_dir / "model.safetensors").is_file():
                t = tstate.tmp_dir(out, 0)
                save_checkpoint(
                    t, model, mstats, extra={"note": "initial weights of a LoRA run without a base"}
                )
                tstate.commit(t, base_dir)
                (out / "LATEST").unlink(missing_ok=True)
            ctx.barrier()
            base_hint, base_layout = str(base_dir.resolve()), "ours"
        base_hash = tlora.state_dict_hash(model)
        targets = tlora.apply_lora(model, cfg.lora)
        lora_meta = tlora.AdapterMeta(
            base_sha256=base_hash,
            base_hint=base_hint,
            base_layout=base_layout,
            lora=dataclasses.asdict(cfg.lora),
            targets=targets,
        )

    # ---------------------------------------------------------------------------------- resume
    start_step = 0
    resume_state = None
    if cfg.resume:
        last = tstate.latest_checkpoint(out)
        if last is None:
            log.info("--resume: no checkpoint in %s yet; starting at step 0", out)
        else:
            resume_state = tstate.load_training_state(last)
            saved = {
                k: v
                for k, v in json.loads(resume_state["train_config"]).items()
                if k not in RESUME_MAY_CHANGE
            }
            now = {
                k: v for k, v in json.loads(json.dumps(cfg.identity())).items() if k not in RESUME_MAY_CHANGE
            }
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
                tlora.load_adapter_state(
                    model, load_file(str(last / tlora.ADAPTER_WEIGHTS)), source=str(last)
                )
            else:
                model.load_state_dict(load_file(str(last / "model.safetensors")), strict=True)
            start_step = int(resume_state["step"])
            if ctx.is_main:
                log.info("resumed from %s at step %d", last, start_step)

    model.to(device)
    loss_module = LossModule(model)
    if ctx.active and cfg.distributed == "ddp":
        from torch.nn.parallel import DistributedDataParallel as DDP

        wrapped: nn.Module = DDP(loss_module, device_ids=[device.index] if device.type == "cuda" else None)
    elif ctx.active and cfg.distributed == "fsdp":
        wrapped = shard_fsdp(loss_module)
    else:
        wrapped = loss_module

    optimizer = build_optimizer(
        wrapped.module.model if isinstance(wrapped, nn.parallel.DistributedDataParallel) else model, cfg.optim
    )
    scheduler = build_scheduler(optimizer, cfg.optim, cfg.steps)
    ema = EMA(model, power=cfg.ema_power, max_decay=cfg.ema_max_decay) if cfg.ema else None
    if resume_state is not None:
        _load_optimizer(optimizer, resume_state["optimizer"], wrapped, cfg)
        scheduler.load_state_dict(resume_state["scheduler"])
        # recompute the current lr from this run's schedule (``steps`` may have changed; same value otherwise)
        for group, base_lr, lam in zip(optimizer.param_groups, scheduler.base_lrs, scheduler.lr_lambdas):
            group["lr"] = base_lr * lam(scheduler.last_epoch)
        scheduler._last_lr = [g["lr"] for g in optimizer.param_groups]
        if ema is not None:
            from safetensors.torch import load_file

            ema.load_state_dict(
                {
                    "shadow": load_file(str(last / tstate.EMA_FILE)),
                    "updates": int(resume_state["ema_updates"]),
                }
            )
        rngs = resume_state["rng"]
        tstate.set_rng_state(rngs[ctx.rank] if ctx.rank < len(rngs) else rngs[0], device)
    else:
        torch.manual_seed(cfg.seed * 7919 + ctx.rank + 1)  # dropout / augmentation differ per rank
        np.random.seed((cfg.seed * 7919 + ctx.rank + 1) % 2**32)

    # ---------------------------------------------------------------------------------- loop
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
    K = mc.noise_samples
    params = [p for p in wrapped.parameters() if p.requires_grad]
    logger = _Logger(cfg, out, ctx.is_main, start_step)
    end_step = cfg.steps if stop_after is None else min(cfg.steps, start_step + stop_after)
    bar = Progress(
        label="finetune" if cfg.lora else "train",
        total=cfg.steps,
        unit="steps",
        enabled=ctx.is_main and cfg.progress,
        initial=start_step,
    )
    losses: list[float] = []
    vals: list[dict[str, float]] = []
    last_ckpt: Path | None = None
    t_start = time.perf_counter()
    t_window, n_window = time.perf_counter(), 0
    it = iter(loader)
    step = start_step
    finished = budget_stop = False
    try:
        for step in range(start_step, end_step):
            tlora.set_train_mode(model, cfg.lora)
            positions = sampler.stream_positions(step)
            optimizer.zero_grad(set_to_none=True)
            loss_sum = torch.zeros((), device=device)
            batches = []
            for a in range(accum):
                batch = next(it)
                batches.append(batch)
                pos = positions[a * micro : (a + 1) * micro]
                noise, t = item_noise(
                    pos,
                    seed=cfg.seed,
                    k=K,
                    pred_horizon=mc.pred_horizon,
                    action_dim=mc.action_dim,
                    num_train_timesteps=mc.num_train_timesteps,
                )
                acts = batch["actions"]
                if bool((acts.abs() > 1.0 + 1e-6).any()):
                    i = int((acts.abs() > 1.0 + 1e-6).flatten(1).any(1).nonzero()[0, 0])
                    raise ActionRangeError(
                        f"step {step}: the normalised action of {train_ds.paths[batch['episode'][i]]}@{batch['step'][i]} is outside [-1, 1]"
                    )
                b = tdata.to_device(batch, device)
                sync = contextlib.nullcontext()
                if a < accum - 1 and hasattr(wrapped, "no_sync"):
                    sync = wrapped.no_sync()
                elif a < accum - 1 and hasattr(wrapped, "set_requires_gradient_sync"):
                    wrapped.set_requires_gradient_sync(False)
                if a == accum - 1 and hasattr(wrapped, "set_requires_gradient_sync"):
                    wrapped.set_requires_gradient_sync(True)
                with sync:
                    with autocast():
                        loss = wrapped(b, noise.to(device), t.to(device))
                    (loss / accum).backward()
                loss_sum += loss.detach().float()
            step_loss = float(ctx.mean(loss_sum / accum))
            if not math.isfinite(step_loss):
                raise _non_finite(step, step_loss, batches, train_ds, model, mstats, out, ctx)
            gnorm = torch.nn.utils.clip_grad_norm_(
                params, cfg.optim.grad_clip if cfg.optim.grad_clip > 0 else float("inf")
            )
            gnorm = float(gnorm.full_tensor() if hasattr(gnorm, "full_tensor") else gnorm)
            if cfg.max_grad_norm_warn and gnorm > cfg.max_grad_norm_warn and ctx.is_main:
                log.warning("step %d: gradient norm %.3g before clipping", step + 1, gnorm)
            lr = scheduler.get_last_lr()[0]
            optimizer.step()
            scheduler.step()
            if ema is not None:
                ema.update(model)
            losses.append(step_loss)
            done = step + 1
            n_window += cfg.global_batch
            rate = n_window / max(1e-9, time.perf_counter() - t_window)
            bar.update(1, note=f"loss {step_loss:.4f}, lr {lr:.2e}, {rate:.1f} samples/s")
            if done % cfg.log_every == 0 or done == end_step:
                rate = n_window / max(1e-9, time.perf_counter() - t_window)
                logger.scalars(
                    done,
                    {
                        "train/loss": step_loss,
                        "train/lr": lr,
                        "train/grad_norm": gnorm,
                        "train/samples_per_s": rate,
                    },
                )
                t_window, n_window = time.perf_counter(), 0
            if val_ds is not None and cfg.val_every and done % cfg.val_every == 0:
                v = validation_loss(wrapped, model, val_ds, cfg, mc, micro, device, autocast, collate)
                if cfg.action_eval_every and done % cfg.action_eval_every == 0:
                    v.update(action_error(wrapped, model, val_ds, cfg, mc, device, autocast, collate))
                vals.append({"step": done, **v})
                logger.scalars(done, v)
                if ctx.is_main:
                    log.info("step %d: %s", done, ", ".join(f"{k} {x:.4g}" for k, x in v.items()))
                    if v.get("val/cloud_sensitivity", 1.0) < BLIND_SENSITIVITY:
                        log.warning(
                            "step %d: the policy is blind to its point clouds: the held-out loss rises only "
                            "%.2f%% when each window gets another window's clouds (proprio shuffled: %+.2f%%)",
                            done,
                            100 * v["val/cloud_sensitivity"],
                            100 * v.get("val/proprio_sensitivity", 0.0),
                        )
            out_of_time = _over_budget(cfg, ctx, t_start, device)
            if done % cfg.save_every == 0 or done == cfg.steps or done == end_step or out_of_time:
                last_ckpt = save_training_checkpoint(
                    out,
                    done,
                    cfg=cfg,
                    ctx=ctx,
                    model=model,
                    wrapped=wrapped,
                    optimizer=optimizer,
                    scheduler=scheduler,
                    ema=ema,
                    stats=mstats,
                    lora_meta=lora_meta,
                    device=device,
                    perception=train_ds.perception,
                )
            if out_of_time:
                budget_stop = True
                if ctx.is_main:
                    log.info(
                        "stopped at step %d: the %g-minute budget (--max-minutes) is spent; --resume continues",
                        done,
                        cfg.max_minutes,
                    )
                break
        finished = True
    finally:
        last = f", last loss {losses[-1]:.4f}" if losses else ""
        ran = bar.done - start_step
        how = ("step" if ran == 1 else "steps") + (
            ", then stopped at the --max-minutes budget"
            if budget_stop
            else ""
            if finished
            else ", then stopped"
        )
        bar.close(f"{ran} {how} (at {bar.done}/{cfg.steps}){last}")
        logger.close()
    elapsed = time.perf_counter() - t_start
    n_steps = len(losses)
    return RunResult(
        step=start_step + n_steps,
        losses=losses,
        checkpoint=last_ckpt,
        out=out,
        val=vals,
        samples_per_s=n_steps * cfg.global_batch / elapsed if elapsed > 0 else 0.0,
        budget_stop=budget_stop,
    )


# ------------------------------------------------------------------------------------------------ pieces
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
) -> Path:
    """Write the checkpoint of ``step`` atomically (rank 0 writes; every rank gathers state and its RNG).

    ``perception``: the point-cloud settings the training data was converted with, kept in ``extra.json`` so
    that ``fp3 run`` / ``fp3 eval`` make the robot's clouds the same way."""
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
    return sorted({round(x) for x in np.linspace(0, n_val - 1, min(n_items, n_val))})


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


@torch.no_grad()
def action_error(wrapped, model, val_ds, cfg: TrainConfig, mc, device, autocast, collate) -> dict[str, float]:
    """DDIM-sampled chunks on held-out windows vs the recorded actions, over the executed steps
    (To-1 .. To-1+Ta-1): mean position error (mm, base frame), mean 6D-rotation L2, mean gripper error."""
    idx = _val_items(len(val_ds), cfg.action_eval_items)
    model.eval()
    try:
        batch = tdata_to(collate([val_ds[i] for i in idx]), device)
        g = torch.Generator().manual_seed(cfg.seed + 12345)
        noise = torch.randn((len(idx), mc.pred_horizon, mc.action_dim), generator=g).to(device)
        with autocast():
            pred = wrapped(batch, noise, None, sample=True).float().cpu().numpy()
    finally:
        _reshard(wrapped)
        model.train()
    lo, hi = mc.obs_horizon - 1, mc.obs_horizon - 1 + mc.action_horizon
    p = val_ds.stats.unnormalize_action(pred)[:, lo:hi]
    gt = val_ds.stats.unnormalize_action(batch["actions"].float().cpu().numpy())[:, lo:hi]
    return {
        "val/action_pos_err_mm": float(np.linalg.norm(p[..., :3] - gt[..., :3], axis=-1).mean() * 1000),
        "val/action_rot6d_err": float(np.linalg.norm(p[..., 3:9] - gt[..., 3:9], axis=-1).mean()),
        "val/action_gripper_err": float(np.abs(p[..., 9] - gt[..., 9]).mean()),
    }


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

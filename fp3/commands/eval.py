"""fp3 eval: score a policy with the FP3 paper's protocol in the MuJoCo twin.

Per task, ``--trials`` trials (the paper: 20) in the training scenes with the training objects (in-domain)
and as many in unseen scenes with unseen objects (in the wild), ``--trials-per-scene`` (5) in each scene.
Every trial is seeded from ``--seed`` and its scene, so the same command gives the same trials; each one is
written to OUT/trials.jsonl and OUT/trials.csv as it ends (with how far it got: the furthest phase, the
closest gripper-object distance, the gripper command's crossings, the chunks' jerk), and the table
(OUT/results.md, OUT/results.csv) gives the success rate with its 95% Wilson interval per cell, in the
paper's layout, then the phase funnel. A trial whose policy never produced a chunk is an error, counted
apart; when every trial ended so, the command exits 1. See docs/eval.md.

Examples::

    fp3 eval --checkpoint runs/clean_table/checkpoint --task clean_table --trials 20
    fp3 eval --policy expert --task stand_up_cup --trials 20     # the privileged scripted expert (a harness check)
    fp3 eval --policy hold --task clean_table --trials 5         # a policy that does nothing: the 0% floor
"""

from __future__ import annotations

import dataclasses
import sys
from typing import Literal

from fp3.commands._placement import TwinPlacement

#: what an eval writes into --out (an --out holding any of them is an earlier eval)
EVAL_FILES = ("trials.jsonl", "trials.csv", "results.md", "results.csv")
#: OUT/policy.json: which policy ran and the perception settings of its clouds (read by ``fp3 view OUT``)
POLICY_FILE = "policy.json"


@dataclasses.dataclass(frozen=True)
class Config(TwinPlacement):
    checkpoint: str = ""
    """policy checkpoint (our checkpoint folder or a released FP3 .pth); needed with --policy checkpoint"""
    task: str = "clean_table"
    """the twin task: clean_table or stand_up_cup"""
    trials: int = 20
    """trials per setting (the paper: 20)"""
    trials_per_scene: int | None = None
    """trials in each scene (the paper: 5; default 5, or --trials when that is fewer)"""
    settings: tuple[Literal["in_domain", "in_the_wild"], ...] = ("in_domain", "in_the_wild")
    """which settings to run: in_domain (training scenes, seen objects), in_the_wild (unseen scenes and objects)"""
    policy: Literal["checkpoint", "expert", "hold"] = "checkpoint"
    """checkpoint: the FP3 policy of --checkpoint; expert: the task's scripted expert (privileged: it reads the
    object's true pose; checks the harness); hold: a policy that never moves (the floor)"""
    out: str = ""
    """output folder (default: outputs/eval/<task>-<policy>)"""
    overwrite: bool = False
    """replace the trials and tables of an earlier eval in --out (without it, such an --out is refused)"""
    seed: int = 0
    """base seed of every placement and of the policy's diffusion noise"""
    mode: Literal["sync", "async"] = "sync"
    """chunk execution, as in fp3 run (sync: as released)"""
    action_horizon: int | None = None
    """actions executed per chunk (default: the checkpoint's; fewer replans sooner, more is refused). The
    observation and prediction horizons are always the checkpoint's"""
    max_seconds: float | None = None
    """time limit of a trial (s); default: the task's (30 s)"""
    record_rollouts: bool = False
    """also write each trial as a raw episode with the camera frames and the predicted chunks (OUT/rollouts)"""
    width: int = 320
    """camera width (px)"""
    height: int = 180
    """camera height (px)"""
    device: str | None = None
    """torch device for the policy (default: cuda if available, else cpu)"""
    language_cache: str = ""
    """folder of cached CLIP instruction embeddings"""
    clip_weights: str = ""
    """CLIP weights file used to fill the language cache on a miss"""
    zero_language: bool = False
    """feed a zero language embedding (the fallback when no --language-cache is given)"""
    progress: bool = True
    """a status line on stderr (trials done, successes, ETA) on a terminal, and a summary at the end"""


def main(config: Config) -> int:
    import logging
    from pathlib import Path

    from fp3.evaluation import EvalConfig, Evaluation, markdown_table
    from robot.errors import ConfigError, RobotError
    from robot.paths import check_output_dir
    from robot.progress import Progress
    from robot.sim.tasks import TASKS

    placement_error = config.placement_problem("fp3 eval")
    if placement_error:
        print(placement_error, file=sys.stderr)
        return 2
    if config.task not in TASKS:
        print(f"fp3 eval: unknown task {config.task!r}; tasks: {sorted(TASKS)}", file=sys.stderr)
        return 2
    try:
        eval_config = EvalConfig(
            task=config.task,
            trials=config.trials,
            trials_per_scene=config.trials_per_scene
            if config.trials_per_scene is not None
            else min(5, max(config.trials, 1)),
            settings=tuple(config.settings),
            seed=config.seed,
            mode=config.mode,
            max_seconds=config.max_seconds,
            width=config.width,
            height=config.height,
            record_rollouts=config.record_rollouts,
            action_horizon=config.action_horizon,
            scene=config.scene_config() if config.placement_given() else None,
            # the scripted policies read the true state: render only when something looks at the frames
            cameras=("third_person", "wrist")
            if config.policy == "checkpoint" or config.record_rollouts
            else (),
        )
    except ConfigError as e:
        print(f"fp3 eval: {e}", file=sys.stderr)
        return 2
    out = Path(config.out or f"outputs/eval/{config.task}-{config.policy}")
    # before the policy loads: an earlier eval's trials are never replaced without being asked
    check_output_dir(out, option="--out")
    earlier = [n for n in EVAL_FILES if (out / n).is_file()]
    if earlier and not config.overwrite:
        print(
            f"fp3 eval: --out {out} holds an earlier eval ({', '.join(earlier)}); pass --overwrite to replace "
            "it, or choose another --out",
            file=sys.stderr,
        )
        return 2
    factory, name = _policy_factory(config)
    if factory is None:
        return name
    _write_policy_record(out, config, name)
    # the runner logs every early end (each success ends its episode) as a warning; the table says it all
    logging.getLogger("fp3.runner.loop").setLevel(logging.ERROR)
    evaluation = Evaluation(eval_config, factory, out=out, policy_name=name)
    n = len(evaluation.trials())
    print(
        f"[eval] {config.task}: {n} trials ({', '.join(config.settings)}), policy {name}, seed {config.seed} "
        f"-> {out}",
        flush=True,
    )

    bar = Progress(label="eval", total=n, unit="trials", enabled=config.progress)
    successes = 0

    def progress(r, i, total):
        nonlocal successes
        successes += bool(r.success)
        if r.success:
            outcome = "SUCCESS"
        elif r.no_chunk:
            outcome = "NO CHUNK (an error: the policy produced none)"
        else:
            outcome = f"failure, furthest phase {r.furthest_phase}"
        bar.write(
            f"[eval] {i:>3}/{total} {r.setting:<11} {r.scene_id:<24} trial {r.trial} "
            f"{outcome} ({r.ticks} ticks, {r.wall_seconds:.1f} s)"
        )
        bar.set(i, note=f"{successes} succeeded")

    try:
        results = evaluation.run(progress=progress)
    except RobotError as e:
        bar.close(f"stopped after {bar.done}/{n} trials, {successes} succeeded")
        print(f"fp3 eval: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        bar.close(f"interrupted after {bar.done}/{n} trials, {successes} succeeded")
        print(f"\n[eval] interrupted; the finished trials are in {out / 'trials.jsonl'}", file=sys.stderr)
        return 130
    bar.close(f"{successes}/{len(results)} trials succeeded")
    print()
    print(markdown_table(results, policy=name))
    print(f"[eval] written: {out / 'results.md'}, {out / 'results.csv'}, {out / 'trials.csv'}")
    errors = [r for r in results if r.no_chunk]
    if errors and len(errors) == len(results):
        # nothing was scored: a checkpoint that cannot run here is not a 0% policy
        print(
            f"fp3 eval: every trial ({len(errors)}/{len(results)}) ended without a chunk: the policy never "
            f"produced one ({' '.join(errors[0].message.split()) or 'no message'}); nothing was scored",
            file=sys.stderr,
        )
        return 1
    if errors:
        print(
            f"[eval] {len(errors)} of {len(results)} trials ended without a chunk (errors, left out of the "
            f"rates; end_state no_chunk in {out / 'trials.csv'})",
            file=sys.stderr,
        )
    return 0


def _policy_factory(config: Config):
    """(factory, name) for the chosen policy; (None, exit status) after printing why it cannot be built."""
    if config.policy == "hold":
        from fp3.evaluation.policies import HoldPolicy

        policy = HoldPolicy()
        return (lambda twin, rng: policy), "hold"
    if config.policy == "expert":
        from teleop.experts import expert_policy_factory

        return expert_policy_factory(config.task), "scripted expert (privileged)"
    from fp3.commands._checkpoint import CheckpointOptionError, checkpoint_path, load_checkpoint_policy

    try:
        path = checkpoint_path(config.checkpoint, command="eval", otherwise="--policy expert / --policy hold")
        loaded = load_checkpoint_policy(
            path,
            command="eval",
            device=config.device,
            language_cache=config.language_cache,
            clip_weights=config.clip_weights,
            zero_language=config.zero_language,
            seed=config.seed,
        )
    except CheckpointOptionError as e:
        print(e, file=sys.stderr)
        return None, e.status
    from fp3.runner.policies import runner_horizons
    from robot.errors import ConfigError

    try:
        runner_horizons(loaded.policy, action_horizon=config.action_horizon)
    except ConfigError as e:
        print(f"fp3 eval: {e}", file=sys.stderr)
        return None, 2
    return (lambda twin, rng: loaded.policy), loaded.name


def _write_policy_record(out, config: Config, name: str) -> None:  # noqa: ANN001
    """OUT/policy.json: the policy and the perception settings its clouds were made with, so that ``fp3 view
    OUT`` shows the rollouts' clouds as the policy saw them."""
    import json
    from pathlib import Path

    record = {"policy": config.policy, "name": name, "checkpoint": "", "perception": None}
    if config.policy == "checkpoint":
        from fp3.runner.policies import checkpoint_perception

        record["checkpoint"] = str(Path(config.checkpoint).resolve())
        record["perception"] = dataclasses.asdict(checkpoint_perception(config.checkpoint))
    Path(out).mkdir(parents=True, exist_ok=True)
    (Path(out) / POLICY_FILE).write_text(json.dumps(record, indent=2) + "\n")

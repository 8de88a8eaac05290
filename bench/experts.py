"""Success rate of the twin's scripted experts (teleop/experts.py) over randomised episodes.

    python bench/experts.py                  # 40 episodes per task: 5 per training scene
    python bench/experts.py --episodes 80 --unseen --seed 3

Each episode: the task's placement drawn from (seed, scene, episode), the expert driven through
``RobotEnv.step`` (the safety layer) at 15 Hz without cameras (the experts read the true state), scored by
the task's success check. Prints a table per scene, the median wall time per episode, and as its last
line the headline: the lowest task success rate.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np


def run_task(name: str, episodes: int, seed: int, unseen: bool) -> tuple[int, int, list[float], list[str]]:
    from robot.sim import TwinConfig
    from robot.sim.tasks import get_task
    from teleop.experts import make_expert

    task = get_task(name)
    scenes = list(task.train_scenes) + (list(task.unseen_scenes) if unseen else [])
    per_scene = max(1, episodes // len(scenes))
    ok = total = 0
    times: list[float] = []
    lines: list[str] = []
    for s_idx, scene in enumerate(scenes):
        twin = task.make_twin(scene, TwinConfig(width=64, height=36))
        good = 0
        with twin.env(roles=()) as env:
            for i in range(per_scene):
                rng = np.random.default_rng([seed, s_idx, i])
                t0 = time.perf_counter()
                placement = task.place(twin, scene, rng)
                env.reset()
                expert = make_expert(task, twin, rng)
                expert.reset()
                for _ in range(int(task.max_seconds * twin.config.control_hz)):
                    env.step(expert.act(env.observe()))
                    if expert.episode_end() is not None:
                        break
                success = bool(expert.episode_end())
                times.append(time.perf_counter() - t0)
                good += success
                if not success:
                    lines.append(f"    failed: {scene.scene_id} episode {i} placement {placement}")
        twin.close()
        ok += good
        total += per_scene
        lines.append(f"  {name:<13} {scene.scene_id:<24} {scene.obj.object_id:<20} {good:>3}/{per_scene}")
    return ok, total, times, lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=40, help="episodes per task (spread over the scenes)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tasks", nargs="+", default=["clean_table", "stand_up_cup"])
    ap.add_argument("--unseen", action="store_true", help="also run the unseen scenes")
    args = ap.parse_args()
    rates = {}
    for name in args.tasks:
        ok, total, times, lines = run_task(name, args.episodes, args.seed, args.unseen)
        print("\n".join(lines))
        rates[name] = ok / total
        print(
            f"{name}: {ok}/{total} = {100 * ok / total:.1f}% success, median {statistics.median(times):.2f} s "
            f"wall per episode",
            flush=True,
        )
    worst = min(rates, key=rates.get)
    print(f"lowest expert success rate: {100 * rates[worst]:.1f}% ({worst})")
    return 0


if __name__ == "__main__":
    sys.exit(main())

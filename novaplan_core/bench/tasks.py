"""``novaplan bench tasks``: the simulated task suite run autonomously, scored by ground truth.

Each task runs ``trials`` episodes (seeds ``seed``, ``seed + 1``, ...) under the
auto-approving supervisor with the default failure-mode mix. Per task it reports
the episode success rate, the per-step success (the fraction of trials with at least
k steps done, like the paper's long-horizon figure), recoveries triggered and
succeeded, the critic's verdicts against ground truth per executed step
(``critic_true_pos``, ``critic_false_pos``, ``critic_false_neg``, ``critic_true_neg``),
and the wall time per executed step; and it draws per-step success per
task into a PNG.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import IO

import numpy as np

from novaplan_core.bench.engines import ENGINES, EpisodeOutcome, EpisodeSpec, engine_json, run_on_ray
from novaplan_core.bench.machine import machine_record
from novaplan_core.config import NovaPlanConfig
from novaplan_core.errors import ConfigError
from novaplan_core.planning.loop_base import CRITIC_OUTCOMES


def summarise(task_results: Sequence[dict], steps_total: int) -> dict:
    """One task's entry of the benchmark JSON from its episodes' ``EpisodeResult.to_json()``.

    ``step_success[k - 1]`` is the fraction of episodes with step k done; an episode whose own
    ``steps_total`` is below k (a search that found the block in the first drawer) counts when it
    did all of its steps. ``steps_total`` is the longest episode's.
    """
    n = len(task_results)
    if n == 0:
        raise ConfigError("a task needs at least one trial to summarise")
    done = np.array([r["steps_completed"] for r in task_results])
    # an episode with fewer steps (the block in the first drawer searched) that finished has done them all
    own = np.array([r.get("steps_total", steps_total) for r in task_results])
    executed = sum(max(1, r.get("executed_steps", 0)) for r in task_results)
    # the critic's verdict against ground truth per executed step, summed (episodes without an evaluator add none)
    critic = {f"critic_{k}": int(sum((r.get("critic") or {}).get(k, 0) for r in task_results))
              for k in CRITIC_OUTCOMES}
    return {
        "success_rate": float(np.mean([r["success"] for r in task_results])),
        **critic,
        "step_success": [float(np.mean(done >= np.minimum(k, own))) for k in range(1, steps_total + 1)],
        "recoveries_triggered": int(sum(r["recoveries"] for r in task_results)),
        "recoveries_succeeded": int(sum(r.get("recoveries_succeeded", 0) for r in task_results)),
        "wall_s_per_step": round(float(sum(r["wall_s"] for r in task_results) / executed), 2),
    }


def draw_step_success(tasks: dict[str, dict], path: Path, title: str) -> Path:
    """Per-step success per task, one line each (step k on x, fraction of trials on y)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.0, 4.2), dpi=120)
    styles = [("o", "-"), ("s", "--"), ("^", "-."), ("D", ":"), ("v", "-"), ("P", "--"), ("X", "-.")]
    longest = 1
    for k, (name, entry) in enumerate(sorted(tasks.items())):
        ys = entry["step_success"]
        longest = max(longest, len(ys))
        marker, line = styles[k % len(styles)]
        # tasks with the same numbers would hide each other: later ones draw smaller, on top
        ax.plot(range(1, len(ys) + 1), ys, marker=marker, linestyle=line, markersize=9 - 0.8 * (k % 6),
                linewidth=2.2 - 0.2 * (k % 6), label=f"{name} ({entry['success_rate']:.0%} full)")
    ax.set_xticks(range(1, longest + 1))
    ax.set_xlabel("step")
    ax.set_ylabel("trials with this step done")
    ax.set_ylim(-0.03, 1.03)
    ax.grid(alpha=0.3)
    ax.set_title(title)
    ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def run_tasks_benchmark(
    trials: int, seed: int, *, tasks: Sequence[str] | None = None, runs_dir: Path = Path("runs"),
    figure: Path | None = None, cfg: NovaPlanConfig | None = None,
    progress: Callable[[str], None] | None = None, engine: str = "local", workers: int | None = None,
    address: str | None = None, stream: IO[str] | None = None,
) -> dict:
    """Run every task (or ``tasks``) ``trials`` times; returns the benchmark JSON object.

    ``engine`` ``local`` runs the episodes here one after another; ``ray`` runs them as Ray tasks
    (``bench.engines``: ``workers`` CPUs of a local instance, or the cluster at ``address``) with a
    progress bar on ``stream`` (stderr). Per seed the results are the same either way. Besides the
    per-task summary the JSON lists every episode (``episodes``, in the suite's order, with its CPU
    time ``cpu_s`` beside its ``wall_s``) and the engine with the episodes a failed worker made it
    retry or lose (``engine``).
    """
    from novaplan_core.sim.tasks import TASKS, make_task

    if trials < 1:
        raise ConfigError(f"--trials={trials} must be >= 1")
    names = list(tasks) if tasks else sorted(TASKS)
    unknown = [n for n in names if n not in TASKS]
    if unknown:
        raise ConfigError(f"unknown tasks {unknown}; known tasks: {sorted(TASKS)}")
    if engine not in ENGINES:
        raise ConfigError(f"--engine={engine!r}; known engines: {list(ENGINES)}")
    if engine == "local" and (workers is not None or address is not None):
        raise ConfigError(f"--workers={workers} / --address={address!r} apply to --engine ray only")
    cfg = cfg or NovaPlanConfig()
    specs = [EpisodeSpec(name, seed + k, k) for name in names for k in range(trials)]
    if engine == "local":
        outcomes = _run_local(specs, trials, cfg, runs_dir / "bench_tasks", progress or (lambda msg: None))
        engine_info = engine_json("local", 1, None, outcomes)
    else:
        outcomes, engine_info = run_on_ray(specs, cfg, runs_dir / "bench_tasks", workers=workers, address=address,
                                           stream=stream)
    out: dict[str, dict] = {}
    for name in names:
        results = [o.result for o in outcomes if o.spec.task == name and o.result is not None]
        if results:  # a task whose every episode was lost to failed workers is in engine["lost"] only
            out[name] = summarise(results, max(make_task(name, seed + k).steps_total for k in range(trials)))
    episodes = [{"task": o.spec.task, "seed": o.spec.seed, "attempts": o.attempts, **(o.result or {"lost": True})}
                for o in outcomes]
    fig_path = figure or runs_dir / f"bench_tasks_seed{seed}_trials{trials}.png"
    draw_step_success(out, fig_path, f"NovaPlan simulated suite: per-step success ({trials} trials, seed {seed})")
    return {"seed": seed, "trials": trials, "tasks": out, "figure": str(fig_path), "engine": engine_info,
            "episodes": episodes, "machine": machine_record()}


def _run_local(specs: Sequence[EpisodeSpec], trials: int, cfg: NovaPlanConfig, runs_root: Path,
               say: Callable[[str], None]) -> list[EpisodeOutcome]:
    """The ``local`` engine: every episode in this process, in order, one world reused while its scene fits."""
    from novaplan_core.planning.loop import EpisodeRunner
    from novaplan_core.sim.tasks import make_task, world_for
    from novaplan_core.supervisor import AutoSupervisor

    outcomes = []
    world = None
    for spec in specs:
        name, k = spec.task, spec.trial
        task = make_task(name, spec.seed)
        world = world_for(task, spec.seed, world if k > 0 else None)  # each task starts on a new world
        say(f"{name}: trial {k + 1}/{trials} (seed {spec.seed})")

        def step_progress(msg: str, name: str = name) -> None:
            say(f"  {name}: {msg}")

        runner = EpisodeRunner(world, task, AutoSupervisor(), cfg, runs_root=runs_root, seed=spec.seed,
                               progress=step_progress)
        cpu0 = time.process_time()
        res = runner.run()
        cpu_s = round(time.process_time() - cpu0, 2)  # this process's CPU time, all threads, seconds
        outcomes.append(EpisodeOutcome(spec, {**res.to_json(), "cpu_s": cpu_s}, attempts=1))
        say(f"{name}: trial {k + 1}: {'success' if res.success else 'failure'}, "
            f"{res.steps_completed}/{res.steps_total} steps"
            + (f" ({res.error})" if res.error else ""))
    return outcomes

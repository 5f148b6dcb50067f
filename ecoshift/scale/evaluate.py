"""``ecoshift evaluate --ray``: the evaluation grid as Ray tasks, one task per grid cell.

Each task runs :func:`plant_sim.evaluate.run_job` — the function the serial loop runs — on a
job description (controller, cycle, grade file, mass) and returns its ``RunResult``; results
are put back in grid order, so the tables, JSON and traces are the serial run's. A cell needs
one CPU (the plant kernel is single-threaded); the plant kernel's numba cache is compiled once
per worker process and reused by its later tasks.
"""

from __future__ import annotations

from collections.abc import Sequence

from ecoshift.scale.runtime import gather, ray_session, unwrap_task_error
from plant_sim.evaluate import EvalJob, EvalSettings, GridRunner, run_job
from plant_sim.rollout import RunResult


def run_grid_ray(
    ray, jobs: Sequence[EvalJob], settings: EvalSettings, progress: bool = True
) -> list[RunResult]:
    """Every job as a Ray task on the connected Ray; results in job order."""
    task = ray.remote(num_cpus=1, max_retries=1)(run_job)
    settings_ref = ray.put(settings)
    refs = [task.remote(job, settings_ref) for job in jobs]
    try:
        return gather(ray, refs, "evaluate", progress)
    except Exception as exc:
        for ref in refs:
            ray.cancel(ref)
        raise unwrap_task_error(exc) from None


def ray_runner(address: str | None, num_cpus: int | None) -> GridRunner:
    """A runner for ``plant_sim.evaluate.main``: connect (or start Ray), run, disconnect."""

    def run(jobs: Sequence[EvalJob], settings: EvalSettings) -> list[RunResult]:
        with ray_session(address, num_cpus) as ray:
            return run_grid_ray(ray, jobs, settings)

    return run

"""``ecoshift collect --ray``: many plant + controller pairs at once, each on its own bus.

One Ray task per (cycle, seed) starts a python-can-remote hub on 127.0.0.1 of the node it runs
on (a bus nobody else uses), runs the two node processes of
:func:`training.collect.collect_one` on it — the serial collect's own code — and stops the
hub. A pair is two processes in lockstep that take turns, so a task asks for one CPU. Logs,
traces and node JSON are written to OUT (a shared file system on a cluster); the manifest is
the serial one, runs in (cycle, seed) order.
"""

from __future__ import annotations

from pathlib import Path

from ecoshift.scale.runtime import gather, ray_session, unwrap_task_error

BUS_LABEL = "hub per pair (collect --ray)"


def collect_on_own_hub(cycle: str, seed: int, out: str, settings: tuple) -> dict:
    """One drive on a hub of its own (runs inside a Ray task)."""
    from controller.hub import Hub
    from training.collect import collect_one

    policy, fmt, explore, randomize_lead, max_periods, timeout_s = settings
    hub = Hub(port=0).start()
    try:
        bus = ["-i", "remote", "-c", hub.url]
        return collect_one(
            cycle, seed, Path(out), bus, policy, fmt, explore, randomize_lead, max_periods,
            timeout_s,
        )  # fmt: skip
    finally:
        hub.stop()


def ray_runner(address: str | None, num_cpus: int | None, progress: bool = True):
    """A runner for :func:`training.collect.collect`: one Ray task per (cycle, seed)."""

    def run(jobs: list[tuple[str, int]], out: Path, settings: tuple) -> list[dict]:
        with ray_session(address, num_cpus) as ray:
            task = ray.remote(num_cpus=1, max_retries=1)(collect_on_own_hub)
            out_abs = str(Path(out).resolve())
            refs = [task.remote(c, s, out_abs, settings) for c, s in jobs]
            try:
                return gather(ray, refs, "collect", progress)
            except Exception as exc:
                for ref in refs:
                    ray.cancel(ref)
                raise unwrap_task_error(exc) from None

    return run

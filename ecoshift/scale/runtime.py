"""Connect to Ray: an existing cluster (``--address`` / ``RAY_ADDRESS``) or an embedded local one.

The embedded instance is for one machine: it is pinned to 127.0.0.1 (every Ray process binds
the loopback address only), starts no dashboard, and is shut down when the command ends. On a
cluster nothing is started: the command connects as a driver and submits tasks; the cluster's
nodes must have the same ecoshift checkout installed (``pip install -e ".[scale]"``).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

INSTALL_HINT = "pip install -e '.[scale]'  (pins ray)"


class RayUnavailable(RuntimeError):
    """Ray is not installed (the ``scale`` extra) or the cluster cannot be reached."""


def import_ray(local: bool = True) -> Any:
    """``ray``, or :class:`RayUnavailable` naming the extra to install.

    ``local``: this process will start an embedded instance, so Ray's node address is pinned
    to the loopback (a cluster driver must keep its network address: the nodes reach it)."""
    if local:
        # With this set (read when ray is first imported) Ray advertises and binds 127.0.0.1
        # instead of the machine's network address, as it does on macOS and Windows.
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
        # Ray starts its workers at niceness 15 by default; here they do the command's own
        # work (the serial command runs at the caller's niceness), so they keep the caller's.
        os.environ.setdefault("RAY_worker_niceness", "0")
    try:
        import ray
    except ModuleNotFoundError as exc:
        raise RayUnavailable(f"--ray needs ray: {INSTALL_HINT}") from exc
    return ray


def resolve_address(address: str | None) -> str | None:
    """The cluster to join: ``--address``, else ``$RAY_ADDRESS``, else None (embedded)."""
    return address or os.environ.get("RAY_ADDRESS") or None


def is_loopback(address: str) -> bool:
    """A cluster address on this machine's loopback (``ray start --head
    --node-ip-address=127.0.0.1``): the driver must then keep 127.0.0.1 too, where Ray would
    otherwise swap it for the machine's network address and miss the head."""
    host = address.split("://")[-1].rsplit(":", 1)[0].strip("[]")
    return host in ("127.0.0.1", "localhost", "::1")


def use_cluster_token() -> None:
    """A Ray 2.60 cluster started with ``ray start`` requires its token (``~/.ray/auth_token``,
    or ``RAY_AUTH_TOKEN`` / ``RAY_AUTH_TOKEN_PATH``), but a driver joining it sends the token
    only with ``RAY_AUTH_MODE=token``; without it the join fails with "InvalidAuthToken" after
    a long wait. Set that mode when a token is there and the user chose no mode."""
    if os.environ.get("RAY_AUTH_MODE"):
        return
    token_file = os.environ.get("RAY_AUTH_TOKEN_PATH") or os.path.expanduser("~/.ray/auth_token")
    if os.environ.get("RAY_AUTH_TOKEN") or os.path.isfile(token_file):
        os.environ["RAY_AUTH_MODE"] = "token"


def local_init_kwargs(num_cpus: int | None = None) -> dict[str, Any]:
    """``ray.init`` arguments of the embedded instance: loopback only, no dashboard."""
    kw: dict[str, Any] = {
        # "local": always a new instance; without it ray.init() joins a cluster that
        # `ray start` left on this machine (/tmp/ray/ray_current_cluster) and then refuses
        # num_cpus
        "address": "local",
        "include_dashboard": False,
        "_node_ip_address": "127.0.0.1",
        "logging_level": "warning",
    }
    if num_cpus is not None:
        if num_cpus < 1:
            raise ValueError(f"--num-cpus={num_cpus} must be >= 1")
        kw["num_cpus"] = num_cpus
    return kw


def start_local(ray: Any, num_cpus: int | None = None, attempts: int = 3) -> None:
    """``ray.init`` of the embedded instance, retried: on a loaded machine a Ray process can
    miss Ray's fixed start-up deadline (the raylet waits ~30 s for its agents), which fails
    the whole command although a second start works."""
    for attempt in range(1, attempts + 1):
        try:
            ray.init(**local_init_kwargs(num_cpus))
            return
        except Exception as exc:  # Ray raises plain Exception for a start-up timeout
            ray.shutdown()
            if attempt == attempts or "timed out during startup" not in str(exc):
                raise RayUnavailable(f"the embedded Ray did not start: {exc}") from None


@contextmanager
def ray_session(address: str | None = None, num_cpus: int | None = None) -> Iterator[Any]:
    """Yield ``ray`` connected to a cluster or to a fresh embedded instance.

    A Ray already initialised in this process (a test fixture, a notebook) is used as it is and
    left running; one started here is shut down on exit.
    """
    target = resolve_address(address)
    if target:
        use_cluster_token()
    ray = import_ray(local=target is None or is_loopback(target))
    if ray.is_initialized():
        yield ray
        return
    try:
        if target:
            ray.init(address=target, logging_level="warning")
        else:
            start_local(ray, num_cpus)
    except ConnectionError as exc:
        raise RayUnavailable(f"cannot reach the Ray cluster at {target}: {exc}") from None
    try:
        yield ray
    finally:
        ray.shutdown()


def gather(ray: Any, refs: list, desc: str, progress: bool = True) -> list:
    """Results of ``refs`` in their order, with a progress bar as they complete.

    A task's exception is raised here as its own type (Ray wraps it; the wrapper is also an
    instance of the original class, so callers catch what the serial code raises).
    """
    from tqdm import tqdm

    pending = list(refs)
    with tqdm(total=len(refs), desc=desc, unit="task", disable=not progress) as bar:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            bar.update(len(done))
            for ref in done:
                ray.get(ref)  # raise the first failure now, not after the whole grid
    return ray.get(list(refs))


def unwrap_task_error(exc: BaseException) -> BaseException:
    """The user's exception inside a Ray task error (for a one-line CLI message)."""
    cause = getattr(exc, "cause", None)
    return cause if isinstance(cause, BaseException) else exc

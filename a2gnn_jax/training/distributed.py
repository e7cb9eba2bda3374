"""Distributed start-up: joining JAX's multi-process runtime (`initialize_distributed`),
failing fast on a malformed, unresolvable or unanswering coordinator."""
from __future__ import annotations

import os
import re
import socket
import sys
import time
from typing import Optional

import jax

from a2gnn_jax.config import ConfigError

DEFAULT_DISTRIBUTED_TIMEOUT_S = 60   # how long process start-up waits for the others
# HOST:PORT, HOST a name, an IPv4 address or a bracketed IPv6 address.
_COORDINATOR = re.compile(r"(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9](?:[A-Za-z0-9._-]*[A-Za-z0-9])?)"
                          r":([0-9]{1,5})")


class DistributedStartError(ValueError):
    """The processes of a multi-process run could not be joined (bad, unresolvable or
    unanswering coordinator)."""


def parse_coordinator(address: str, name: str = "--coordinator") -> tuple[str, int]:
    """(host, port) of a coordinator address HOST:PORT; a ConfigError naming `name` and
    the address when it is malformed or its port is outside 1..65535."""
    match = _COORDINATOR.fullmatch(address) if isinstance(address, str) else None
    if match is None or not 1 <= int(match.group(2)) <= 65535:
        raise ConfigError(f"{name}={address!r}: expected HOST:PORT with a port in 1..65535 "
                          "(10.0.0.1:8476, node0:8476, [::1]:8476)")
    return match.group(1).strip("[]"), int(match.group(2))


def _wait_for_coordinator(host: str, port: int, address: str, timeout_s: float) -> None:
    """Returns once something accepts TCP connections at host:port (process 0's
    coordination service); DistributedStartError after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while True:
        remaining = deadline - time.monotonic()
        try:
            with socket.create_connection((host, port), timeout=max(0.1, min(2.0, remaining))):
                return
        except OSError as error:
            if time.monotonic() + 0.25 >= deadline:
                raise DistributedStartError(
                    f"--coordinator={address}: nothing answered there within {timeout_s:g} s "
                    f"({error}); process 0 serves it: is it running, and is the address "
                    "reachable from this host? (--distributed-timeout sets the wait)") from None
            time.sleep(0.25)


def initialize_distributed(coordinator: Optional[str] = None,
                           num_processes: Optional[int] = None,
                           process_id: Optional[int] = None,
                           timeout_s: int = DEFAULT_DISTRIBUTED_TIMEOUT_S) -> None:
    """Joins JAX's multi-process runtime (call before anything touches a device).

    With all three arguments: the coordinator's HOST:PORT (process 0 serves it), the
    number of processes and this one's id; with none: what `jax.distributed.initialize`
    finds in the environment (SLURM, Open MPI, Kubernetes, Cloud TPU, or JAX_COORDINATOR_
    ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID). CPU collectives (used when the devices
    are CPUs, as in the tests) go through gloo.

    Fails fast: a malformed address is a ConfigError and an unresolvable host a
    DistributedStartError at once; a line on stderr names the coordinator waited for; a
    process other than 0 gives up with a DistributedStartError when nothing answers at
    the address within `timeout_s` seconds; and every process then waits at most
    `timeout_s` for the others to join (past it JAX ends the process with its own message).
    """
    given = [value is not None for value in (coordinator, num_processes, process_id)]
    if any(given) and not all(given):
        raise ConfigError("--coordinator, --num-processes and --process-id go together "
                          f"(got coordinator={coordinator!r}, num_processes={num_processes!r}, "
                          f"process_id={process_id!r})")
    if isinstance(timeout_s, bool) or not isinstance(timeout_s, int) or timeout_s < 1:
        raise ConfigError(f"--distributed-timeout={timeout_s!r}: expected an integer number of "
                          "seconds >= 1")
    if num_processes is not None and not 0 <= process_id < num_processes:
        raise ConfigError(f"--process-id={process_id}: expected 0..{num_processes - 1}")
    name, address = "--coordinator", coordinator
    if address is None and os.environ.get("JAX_COORDINATOR_ADDRESS"):
        name, address = "JAX_COORDINATOR_ADDRESS", os.environ["JAX_COORDINATOR_ADDRESS"]
    if address is not None:
        host, port = parse_coordinator(address, name)
        try:
            socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
        except OSError as error:
            raise DistributedStartError(f"{name}={address}: cannot resolve the host {host!r} "
                                        f"({error})") from None
    who = (f"process {process_id} of {num_processes}" if process_id is not None
           else "this process")
    where = (f"the coordinator at {address}" if address is not None
             else "the processes the cluster's environment describes")
    serving = " (served by this process)" if process_id == 0 else ""
    print(f"{who}: waiting up to {timeout_s} s for {where}{serving}", file=sys.stderr,
          flush=True)
    if coordinator is not None and process_id != 0:
        _wait_for_coordinator(host, port, coordinator, timeout_s)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                               process_id=process_id, initialization_timeout=timeout_s)

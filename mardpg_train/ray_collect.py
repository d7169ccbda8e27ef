"""Collector workers as Ray actors (``mardpg train --ray [--ray-address HOST:PORT]``).

Each Ray actor owns one :class:`~mardpg_train.collect.CollectorCore` (the same worlds, seeds,
noise RNG and episode assembly as a local worker process), so a run collects the same episodes
on a Ray cluster as on the local pool: only the transport differs. :class:`RayConn` gives a Ray
actor the ``send``/``recv`` shape of the pipe to a local worker, so
:class:`~mardpg_train.collect.Collector` drives both the same way.

On a cluster every node needs this package importable (``pip install mardpg-nav[sim,train]``);
``--ray-address`` names the head node (``ray start --head`` prints it), empty = a Ray instance
started on this machine.
"""

from __future__ import annotations

import os
import socket
from typing import Any


def check_address(address: str, timeout_s: float = 3.0) -> None:
    """One-line ValueError unless something accepts TCP connections at ``HOST:PORT``."""
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ValueError(f"--ray-address {address!r}: expected HOST:PORT of a Ray head node")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout_s):
            pass
    except OSError as e:
        raise ValueError(
            f"--ray-address {address}: no Ray head node answers there "
            f"({e.strerror or type(e).__name__}); start one with `ray start --head` or leave "
            "--ray-address empty for a local Ray"
        ) from None


def init_ray(address: str) -> Any:
    """Connect to (or start) Ray once per process; returns the ``ray`` module."""
    try:
        import ray
    except ImportError:
        raise ValueError(
            "--ray needs the ray package: pip install 'mardpg-nav[distributed]'"
        ) from None
    if not ray.is_initialized():
        if address:
            check_address(address)
        ray.init(
            address=address or None,
            include_dashboard=False,
            log_to_driver=False,
            configure_logging=False,
            ignore_reinit_error=True,
        )
    return ray


class _Worker:
    """The body of one Ray actor: a CollectorCore behind a (status, result) call."""

    def __init__(self, args: tuple):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 1)  # pybullet prints a line per world on the C stdout
        import torch

        from .collect import CollectorCore

        torch.set_num_threads(1)
        self.error = None
        try:
            self.core = CollectorCore(*args)
        except Exception as e:  # noqa: BLE001 - reported through ready()
            self.core, self.error = None, f"{type(e).__name__}: {e}"

    def ready(self) -> tuple[str, Any]:
        return ("error", self.error) if self.error else ("ok", None)

    def call(self, cmd: str, arg: tuple) -> tuple[str, Any]:
        try:
            return "ok", getattr(self.core, cmd)(*arg)
        except Exception as e:  # noqa: BLE001 - shipped back to the driver
            return "error", f"{type(e).__name__}: {e}"


class RayConn:
    """One Ray collector actor with the ``send``/``recv`` of a worker pipe (FIFO replies)."""

    def __init__(self, ray, args: tuple):
        self._ray = ray
        actor_cls = ray.remote(num_cpus=1)(_Worker)
        self._actor = actor_cls.remote(args)
        self._pending = [self._actor.ready.remote()]

    def send(self, msg: tuple[str, tuple]) -> None:
        cmd, arg = msg
        if cmd == "close":
            self._ray.kill(self._actor)
            return
        self._pending.append(self._actor.call.remote(cmd, arg))

    def recv(self) -> tuple[str, Any]:
        ref = self._pending.pop(0)
        try:
            return self._ray.get(ref)
        except Exception as e:  # noqa: BLE001 - a dead actor: the pipe's EOF
            raise EOFError(str(e)) from None

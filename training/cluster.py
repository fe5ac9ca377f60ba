"""Joining Ray, one way for every command that can (``train_rllib``, ``study --backend ray``):
the address from ``--address`` or ``$RAY_ADDRESS`` checked and probed before ``ray.init`` (which
retries an address nobody answers at for minutes), and the CPUs a command needs checked against
what the cluster has (Ray would otherwise wait for them forever). Imports ray only in
:func:`init_ray`."""

from __future__ import annotations

import os
import socket

#: Seconds to wait for a cluster's address to answer before refusing it.
CONNECT_TIMEOUT_S = 5.0


class ClusterError(ValueError):
    """Ray refused the command: an address it cannot join, too few CPUs."""


def ray_address(given: str | None) -> str | None:
    """The cluster to join: ``given`` (``--address``), else ``$RAY_ADDRESS``, else None (a local
    Ray). ``ValueError`` for a malformed address, or a ``host:port`` nothing answers at."""
    address = given if given is not None else os.environ.get("RAY_ADDRESS") or None
    if address is None:
        return None
    origin = "--address" if given is not None else "RAY_ADDRESS"
    if not isinstance(address, str) or not address.strip():
        raise ValueError(
            f"{origin} must be 'auto', 'host:port' or 'ray://host:port', got {address!r}"
        )
    address = address.strip()
    if address in ("auto", "local"):
        return address
    hostport = address.removeprefix("ray://")
    host, sep, port = hostport.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(
            f"{origin} must be 'auto', 'host:port' or 'ray://host:port' (a port 1..65535), got "
            f"{address!r}"
        )
    try:
        with socket.create_connection(
            (host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT_S
        ) as s:
            speaks_grpc = _answers_http2(s)
    except OSError as exc:
        raise ValueError(
            f"{origin} {address}: no Ray cluster answers there ({exc.strerror or exc}); start "
            "one with `ray start --head` and give the address it prints"
        ) from None
    if not speaks_grpc:
        # ray.init would retry "Failed to connect to GCS" for minutes, deaf to Ctrl-C
        raise ValueError(
            f"{origin} {address}: something answers there, but not a Ray cluster's GCS (no "
            "gRPC; the dashboard's port, or another server?): give the address `ray start "
            "--head` prints (port 6379 by default)"
        )
    return address


# The client preface of HTTP/2 and an empty SETTINGS frame: a gRPC server (Ray's GCS) answers
# with a SETTINGS frame of its own; an HTTP/1 server with a status line, most others not at all.
_H2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes([0, 0, 0, 4, 0, 0, 0, 0, 0])


def _answers_http2(sock: socket.socket) -> bool:
    """Whether the server on ``sock`` answers HTTP/2's preface with a SETTINGS frame (within
    :data:`CONNECT_TIMEOUT_S`)."""
    try:
        sock.sendall(_H2_PREFACE)
        head = b""
        while len(head) < 9:
            chunk = sock.recv(9 - len(head))
            if not chunk:
                return False
            head += chunk
    except OSError:  # a timeout included
        return False
    return head[3] == 4  # the frame type: SETTINGS


def init_ray(address: str | None, needed: int, what: str, num_cpus: int | None = None,
             log_to_driver: bool = False) -> float:  # fmt: skip
    """Start a local Ray (``address`` None: ``num_cpus`` logical CPUs, default the machine's
    and at least ``needed``) or join the cluster at ``address``; ``ClusterError`` if it has
    fewer than ``needed`` CPUs (``what`` says what needs them). Returns the CPUs it has."""
    import ray

    if address is None:
        cpus = num_cpus or max(os.cpu_count() or 1, needed)
        if cpus < needed:
            raise ClusterError(f"--num-cpus {cpus}: {what} needs {needed} CPUs; Ray would wait "
                               "for them forever")  # fmt: skip
        ray.init(num_cpus=cpus, include_dashboard=False, log_to_driver=log_to_driver,
                 configure_logging=False)  # fmt: skip
        return float(cpus)
    try:
        ray.init(address=address, log_to_driver=log_to_driver)
    except ConnectionError as exc:
        raise ClusterError(f"--address {address}: {exc}") from None
    have = float(ray.cluster_resources().get("CPU", 0))
    if have < needed:
        ray.shutdown()
        raise ClusterError(
            f"the cluster at {address} has {have:g} CPUs; {what} needs {needed}: Ray would wait "
            "for them forever"
        )
    return have

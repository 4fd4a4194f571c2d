"""The Ray the ray backend runs on: which cluster (:func:`ray_address`), a check that this
machine can join it (:func:`check_ray_address`), and one run's connection
(:func:`ray_connection`).

``ray.init`` retries a cluster it cannot reach silently, for many minutes: an address where
nothing answers, a ``127.0.0.1`` address that Ray dials as the machine's other address (as it
does while its multi-node support is on, the Linux default), an ``auto`` that reads the file
of a cluster that has stopped, a cluster whose nodes advertise an address this machine cannot
reach. :func:`check_ray_address` makes the connections ``ray.init`` would make, each with a
short timeout, and says what to set instead.

>>> ray_address("10.0.0.5:6379"), ray_address("local")
('10.0.0.5:6379', None)
"""

from __future__ import annotations

import contextlib
import ipaddress
import os
import socket
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

__all__ = [
    "MULTI_NODE_SWITCH",
    "RAY_CONNECT_TIMEOUT",
    "check_cluster_cpus",
    "check_ray_address",
    "ray_address",
    "ray_connection",
]

#: Seconds each connection of :func:`check_ray_address` has before its address is reported as
#: unreachable.
RAY_CONNECT_TIMEOUT = 5.0
#: Ray's switch of its multi-node support: ``0`` keeps a ``127.0.0.1`` address on the loopback.
MULTI_NODE_SWITCH = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
#: What ``--ray-address`` / ``RAY_ADDRESS`` accept, for the messages.
_ADDRESS_FORMS = (
    "the head's host:port (as `ray start --head` prints it), 'auto' (the cluster `ray start` "
    "runs on this machine) or ray://host:port (Ray Client)"
)
#: What to do about an address where nothing answers.
_REACHABLE = (
    f"if the cluster runs on this machine, set {MULTI_NODE_SWITCH}=0 in every process that "
    "starts or joins it (this command included) and give its 127.0.0.1 address; else give an "
    "address this machine can reach"
)

Endpoint = tuple[str, int]


def ray_address(address: str | None = None) -> str | None:
    """The Ray cluster the ray backend joins: ``address`` if given, else ``RAY_ADDRESS``
    (Ray's variable); ``None`` (neither, or ``"local"``): start a private local Ray."""
    address = (address or os.environ.get("RAY_ADDRESS") or "").strip()
    return None if address in ("", "local") else address


def check_ray_address(address: str | None, timeout: float | None = None) -> None:
    """Check, before ``ray.init`` (which retries a dead address for minutes) is called, that
    the cluster at ``address`` answers where this machine will connect to it: the address
    ``ray.init(address)`` dials accepts a connection, answers as a Ray cluster, and each of
    the cluster's nodes answers at the address it advertises.

    Args:
        address: a :func:`ray_address`; ``None`` (a private local Ray) is not checked.
        timeout: seconds each of those connections has (default :data:`RAY_CONNECT_TIMEOUT`).

    Raises:
        ValueError: ``address`` is not an address, ``auto`` finds no cluster, or one of those
            connections fails; the message names the address it tried and what to set.
    """
    if address is None:
        return
    dialed, how = _dialed_endpoint(address, _endpoint(address))
    if dialed is None:
        return
    seconds = RAY_CONNECT_TIMEOUT if timeout is None else timeout
    problem = _no_answer(dialed, seconds)
    if problem is None and not address.startswith("ray://"):  # Ray Client: no GCS there
        problem = _cluster_problem(dialed, seconds)
    if problem is not None:
        problem = "; ".join([problem, *how])
        raise _address_error(address, problem, f"{_REACHABLE}: {_ADDRESS_FORMS}")


def _join(endpoint: Endpoint) -> str:
    host, port = endpoint
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def _no_answer(endpoint: Endpoint, timeout: float) -> str | None:
    """Why ``endpoint`` accepts no TCP connection within ``timeout`` seconds; ``None``: it
    does."""
    try:
        socket.create_connection(endpoint, timeout=timeout).close()
    except OSError as exc:
        reason = "timed out" if isinstance(exc, TimeoutError) else exc.strerror or str(exc)
        return f"nothing answers at {_join(endpoint)} ({reason})"
    return None


def _cluster_problem(gcs: Endpoint, timeout: float) -> str | None:
    """Why the Ray cluster whose GCS is at ``gcs`` cannot be joined from here: it does not
    answer as Ray's GCS, or one of its live nodes does not answer at its advertised address;
    ``None``: neither (or this Ray has no GCS client to ask with)."""
    try:
        from ray import _raylet
    except ImportError:
        return None
    standalone = getattr(getattr(_raylet, "InnerGcsClient", None), "standalone", None)
    if standalone is None:  # another Ray: no GCS client to ask with
        return None
    try:
        client = standalone(_join(gcs), None, int(timeout * 1000))
    except ConnectionError:  # a token is needed (Ray's AuthenticationError): ray.init says so
        return None
    except Exception as exc:  # RpcError: something else answers there, or nothing at all
        return f"{_join(gcs)} does not answer as a Ray cluster ({exc})"
    try:
        nodes = client.get_all_node_info(timeout=timeout).values()
    except Exception as exc:
        return f"the Ray cluster at {_join(gcs)} does not list its nodes ({exc})"
    for node in nodes:
        if node.state != type(node).ALIVE:
            continue
        advertised = (node.node_manager_address, node.node_manager_port)
        problem = _no_answer(advertised, timeout)
        if problem is not None:
            return f"{problem}: a node of the Ray cluster at {_join(gcs)} advertises it"
    return None


def _address_error(address: str, problem: str, advice: str = "") -> ValueError:
    return ValueError(
        f"--ray-address/RAY_ADDRESS {address}: {problem}; {advice or 'give ' + _ADDRESS_FORMS}"
        ", or neither (or 'local') for a private local Ray"
    )


def _endpoint(address: str) -> Endpoint | None:
    """``(host, port)`` of a ``host:port`` or ``ray://host:port`` address; ``None`` for
    ``auto`` (Ray finds it); a ``ValueError`` for anything else."""
    if address == "auto":
        return None
    host, _, port = address.split("://", 1)[-1].rpartition(":")
    host = host.strip("[]")  # [::1]:6379
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise _address_error(address, "not an address")
    return host, int(port)


def _ray_function(name: str) -> Any:
    """Ray's ``ray._private.services.<name>``; ``None`` where this Ray has no such thing."""
    try:
        from ray._private import services
    except ImportError:
        return None
    return getattr(services, name, None)


def _dialed_endpoint(address: str, given: Endpoint | None) -> tuple[Endpoint | None, list[str]]:
    """Where ``ray.init(address)`` connects (``None``: not known), resolved as Ray resolves
    it (``auto`` from ``RAY_ADDRESS``, Ray's cluster file or a cluster process of this
    machine; a local host as the machine's other address while Ray's multi-node support is
    on), and how it got there (for the message)."""
    find = _ray_function("get_ray_address_from_environment")
    resolve = _ray_function("resolve_ip_for_localhost")
    if find is None or resolve is None or address.startswith("ray://"):  # Ray Client: as is
        return given, []
    how = []
    if given is None:
        try:
            found = find("auto", None)
        except ConnectionError as exc:  # no address set, no cluster file, no cluster here
            raise _address_error(address, f"no Ray cluster found ({exc})") from None
        given = _endpoint(found)
        if given is None:
            return None, []
        how.append(f"'auto' found {found} in {_auto_source()}")
    host = resolve(given[0])
    if host != given[0] and not _is_loopback(host):
        how.append(
            f"Ray dials {given[0]} as this machine's other address, {host}, while its "
            "multi-node support is on"
        )
    return (host, given[1]), how


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name
        return False


def _auto_source() -> str:
    """Where Ray found the cluster of ``auto``, for the message."""
    if os.environ.get("RAY_ADDRESS"):
        return "RAY_ADDRESS"
    try:
        from ray._common.utils import get_ray_address_file
    except ImportError:
        return "Ray's cluster file or a cluster process of this machine"
    path = get_ray_address_file(None)
    if Path(path).exists():
        return f"{path}, the file of the last cluster `ray start` started here (has it stopped?)"
    return "a cluster process of this machine"


@contextlib.contextmanager
def _loopback_only(ray: ModuleType) -> Iterator[None]:
    """Keep a private local Ray on 127.0.0.1 while it starts."""
    # Ray replaces a node address of 127.0.0.1 by a reachable one unless its multi-node
    # support is off (ray_constants.ENABLE_RAY_CLUSTER, read from the environment at import).
    constants: Any = getattr(getattr(ray, "_private", None), "ray_constants", None)
    if not hasattr(constants, "ENABLE_RAY_CLUSTER"):  # another Ray: its defaults
        yield
        return
    saved = constants.ENABLE_RAY_CLUSTER
    constants.ENABLE_RAY_CLUSTER = False
    try:
        yield
    finally:
        constants.ENABLE_RAY_CLUSTER = saved


@contextlib.contextmanager
def ray_connection(ray: ModuleType, workers: int, address: str | None) -> Iterator[bool]:
    """Ray for one run; yields whether it is a private local one.

    A Ray this process joined already is left connected; else this process joins ``address``
    (a :func:`ray_address`, checked by :func:`check_ray_address` first) or, for ``None``,
    starts a local Ray of ``workers`` CPUs on 127.0.0.1, and disconnects at the end (a
    cluster it joined keeps running).
    """
    if ray.is_initialized():
        yield False
        return
    if address is None:
        with _loopback_only(ray):
            ray.init(
                address="local",  # not a cluster that ``ray start`` left on this machine
                num_cpus=workers,
                include_dashboard=False,
                log_to_driver=False,
                _node_ip_address="127.0.0.1",
            )
    else:
        check_ray_address(address)
        try:
            ray.init(address=address, log_to_driver=False)  # no num_cpus: refused for a cluster
        except Exception as exc:  # ConnectionError, ValueError, RuntimeError of Ray
            with contextlib.suppress(Exception):
                ray.shutdown()  # whatever the failed ray.init had set up
            raise _address_error(
                address, f"cannot join that Ray cluster (ray.init(address={address!r}): {exc})"
            ) from None
    try:
        yield address is None
    finally:
        ray.shutdown()


def check_cluster_cpus(ray: ModuleType, workers: int) -> None:
    """A ``ValueError`` when the cluster has fewer CPUs than ``workers``: each actor holds
    one for its life, and the units of an actor that never starts would wait forever."""
    cpus = ray.cluster_resources().get("CPU", 0)
    if workers > cpus:
        raise ValueError(
            f"--workers {workers}: the Ray cluster has {cpus:g} CPUs, and each worker holds "
            "one; use --workers <= the cluster's CPUs"
        )

"""The one check of an executor's Dask scheduler address.

Both the study validator (:mod:`calib.study`) and :func:`calib.executors.make_executor`
ask :func:`executor_address_problem`, so that a study file and a program
that builds an executor directly are refused for the same reasons, in the
same words. The check is syntax only: it imports nothing of Dask and opens
no connection, so a malformed address is refused at once instead of after
the client's connection timeout.
"""

from __future__ import annotations

import ipaddress
import re

#: Dask's communication schemes that reach a scheduler in another process.
DASK_SCHEMES = ("tcp", "tls", "ws", "wss", "ucx")
EXAMPLE = "tcp://10.0.0.5:8786"

_HOST_LABEL = re.compile(r"^(?!-)[A-Za-z0-9-]{1,63}(?<!-)$")


def _host_problem(host: str) -> str | None:
    if host.startswith("["):
        if not host.endswith("]"):
            return f"its IPv6 host {host!r} lacks the closing ']'"
        try:
            ipaddress.IPv6Address(host[1:-1])
        except ValueError:
            return f"{host!r} is not an IPv6 address"
        return None
    if not host:
        return "it has no host"
    if len(host) > 253 or not all(_HOST_LABEL.match(label) for label in host.split(".")):
        return f"{host!r} is not a host name or IP address"
    return None


def dask_address_problem(address: str) -> str | None:
    """Why ``address`` is not a Dask scheduler address (``[scheme://]host:port``), or None.

    Dask itself needs the port (it has no default for a client), so
    ``not-an-address`` is refused here rather than after a 10 s connection
    attempt.
    """
    text = address.strip()
    scheme, sep, rest = text.partition("://")
    if not sep:
        scheme, rest = "tcp", text
    if scheme not in DASK_SCHEMES:
        return f"has scheme {scheme!r}; Dask schedulers listen on {', '.join(DASK_SCHEMES)}"
    if "/" in rest or "?" in rest or "@" in rest:
        return "must be scheme://host:port with nothing after the port"
    host, colon, port = rest.rpartition(":")
    if not colon or host.endswith(":") or (":" in host and not host.startswith("[")):
        return "lacks the port (scheme://host:port; a Dask scheduler listens on 8786 unless told otherwise)"
    problem = _host_problem(host)
    if problem is not None:
        return problem
    if not port.isdigit() or not 1 <= int(port) <= 65535:
        return f"has port {port!r}; a port is a number from 1 to 65535"
    return None


def executor_address_problem(kind: str, address: str | None, workers: int | None = None) -> str | None:
    """The one-line reason why ``executor.address`` does not fit ``kind`` and ``workers``, or None.

    The reason names the field (``executor.address ...``); callers prefix
    their file label or wrap it in their own exception.
    """
    if address is None:
        return None
    if kind != "dask":
        return f"executor.address applies to kind 'dask' only, got kind {kind!r} with address {address!r}; remove address or set kind: dask"
    if not isinstance(address, str):
        return f"executor.address must be a string such as {EXAMPLE}, got {type(address).__name__} {address!r}"
    problem = dask_address_problem(address)
    if problem is not None:
        return f"executor.address {problem}, got {address!r}; e.g. {EXAMPLE}"
    if workers is not None:
        return (
            f"executor.workers applies to a LocalCluster only; the cluster at {address} has its own workers "
            f"(drop workers or drop address)"
        )
    return None

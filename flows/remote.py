"""What a sweep on a remote Dask cluster needs from the servers it names, checked up front.

A worker on another machine runs its tasks with the addresses that travel with them
(:class:`tasks.settings.Services`, and Prefect's own settings context). Those addresses
must mean the same thing there: a temporary Prefect server on this machine's 127.0.0.1, a
SQLite file of MLflow, or an artifact folder that is only the default under this
checkout's ``data/`` would each send the workers to something they cannot reach, or to
their own disk. :func:`remote_problems` names each such setting and what to use instead;
a scheduler on this machine (a loopback address) needs none of it.
"""

from __future__ import annotations

import ipaddress
import socket
from urllib.parse import urlsplit

from tasks.settings import Settings, configured_prefect_api

LOOPBACK_NAMES = ("localhost", "localhost.localdomain", "ip6-localhost")


def host_of(address: str) -> str:
    """The host of a URL or of a Dask address (``tcp://host:8786``, ``host:8786``)."""
    text = address.strip()
    if "://" not in text:
        text = f"tcp://{text}"
    return (urlsplit(text).hostname or "").lower()


def is_loopback(address: str) -> bool:
    """Whether ``address`` (URL or Dask address) points at this machine's loopback."""
    host = host_of(address)
    if host in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def scheduler_problem(address: str, timeout_s: float = 5.0) -> str | None:
    """Why no Dask scheduler can be reached at ``address``, or ``None`` if one accepts a
    TCP connection there (within ``timeout_s``; Dask's own client would wait 30 s).

    Addresses of protocols other than ``tcp``, ``tls``, ``ws`` and ``wss`` are left to Dask.
    """
    text = address.strip()
    parts = urlsplit(text if "://" in text else f"tcp://{text}")
    if parts.scheme not in ("tcp", "tls", "ws", "wss"):
        return None
    try:
        port = parts.port
    except ValueError:
        port = None
    if not parts.hostname or port is None:
        return (
            f"--address {address!r}: expected a Dask scheduler's address, tcp://HOST:PORT "
            "(e.g. tcp://10.0.0.5:8786)"
        )
    try:
        with socket.create_connection((parts.hostname, port), timeout=timeout_s):
            return None
    except OSError as err:
        reason = err.strerror or type(err).__name__
        return (
            f"--address {address}: no Dask scheduler answers there ({reason}); start one "
            "(`dask scheduler`) or fix the address"
        )


# long: its docstring; one check per setting
def remote_problems(address: str, settings: Settings, track: bool = True) -> list[str]:
    """What keeps workers behind the scheduler at ``address`` from the run's servers.

    Parameters
    ----------
    address
        The Dask scheduler (``--address``).
    settings
        The settings of the submitting process.
    track
        Whether the sweep logs to MLflow.

    Returns
    -------
    list of str
        One sentence per problem, naming the setting, its value and what to use instead;
        empty for a scheduler on this machine (loopback), where workers share its disk and
        its loopback servers.
    """
    if is_loopback(address):
        return []
    problems = []
    where = f"--address {address}"
    api = configured_prefect_api()
    if not api:
        problems.append(
            f"{where}: PREFECT_API_URL is not set, so this sweep would start a temporary "
            "Prefect server on this machine's 127.0.0.1, which the workers cannot reach; "
            "start a Prefect server they can reach (`prefect server start --host 0.0.0.0`) "
            "and set PREFECT_API_URL=http://<this host>:4200/api"
        )
    elif is_loopback(api):
        problems.append(
            f"{where}: PREFECT_API_URL={api!r} is a loopback address, which means each "
            "worker's own machine there; set it to an address of the Prefect server that "
            "the workers can reach (http://<server host>:4200/api)"
        )
    uri = settings.mlflow_tracking_uri
    if track and not uri.startswith(("http://", "https://")):
        problems.append(
            f"{where}: MLFLOW_TRACKING_URI={uri!r} is a file on this machine; set "
            "MLFLOW_TRACKING_URI to an MLflow tracking server the workers can reach "
            "(`mlflow server --host 0.0.0.0 --backend-store-uri ...`, "
            "http://<server host>:5000), or pass --no-track"
        )
    elif track and is_loopback(uri):
        problems.append(
            f"{where}: MLFLOW_TRACKING_URI={uri!r} is a loopback address; set it to an "
            "address of the MLflow server that the workers can reach"
        )
    store = settings.store_url
    if not settings.store_explicit:
        problems.append(
            f"{where}: the artifact store is the default folder {store} on this machine; set "
            "ILCIRL_STORE_URL to an object store (s3://bucket/prefix, with "
            "?endpoint=http://host:port for an S3-compatible server) or to a folder every "
            "worker mounts at the same path (a shared filesystem)"
        )
    elif store.startswith("s3://"):
        endpoint = next(
            (
                p.split("=", 1)[1]
                for p in urlsplit(store).query.split("&")
                if p.startswith("endpoint=")
            ),
            "",
        )
        if endpoint and is_loopback(endpoint):
            problems.append(
                f"{where}: ILCIRL_STORE_URL={store!r} names a loopback endpoint; use an "
                "address of the object store that the workers can reach"
            )
    return problems

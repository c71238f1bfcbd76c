"""The local Ray instance that ``--executor ray`` starts (no ``--address``) listens on
the loopback address only: Ray has no authentication, and the driver unpickles what
workers return."""

import ipaddress
import os

import pytest

pytestmark = pytest.mark.slow  # subprocesses, sweeps or many compiles: left out of the quick loop (-m "not slow")

ray = pytest.importorskip("ray")
psutil = pytest.importorskip("psutil")


def _loopback(ip: str) -> bool:
    address = ipaddress.ip_address(ip.split("%")[0])
    if getattr(address, "ipv4_mapped", None) is not None:
        address = address.ipv4_mapped  # ::ffff:127.0.0.1, a dual-stack socket bound to 127.0.0.1
    return address.is_loopback


def _ray_processes() -> list:
    """This process's descendants (Ray starts its servers and workers as our children or
    theirs) and any process whose command line names this Ray session's folder."""
    me = psutil.Process()
    procs = {p.pid: p for p in [me, *me.children(recursive=True)]}
    try:
        session = ray._private.worker._global_node.get_session_dir_path()
    except AttributeError:
        session = None
    if session:
        for p in psutil.process_iter(["cmdline"]):
            if session in " ".join(p.info["cmdline"] or []):
                procs.setdefault(p.pid, p)
    return list(procs.values())


def _listening(procs) -> list[tuple[str, str, int]]:
    """(process name, address, port) of every listening TCP socket of ``procs``."""
    found = []
    for p in procs:
        try:
            conns = p.net_connections(kind="tcp") if hasattr(p, "net_connections") else p.connections(kind="tcp")
            name = p.name()
        except (psutil.NoSuchProcess, psutil.ZombieProcess):
            continue
        found += [(name, c.laddr.ip, c.laddr.port) for c in conns if c.status == psutil.CONN_LISTEN]
    return found


def test_local_ray_listens_on_loopback_only(monkeypatch):
    if ray.is_initialized():
        pytest.skip("a Ray instance is already running in this process")
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    from ray._private import ray_constants

    from apfjax.sweep.executors import RayExecutor

    switch = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
    before = os.environ.get(switch), ray_constants.ENABLE_RAY_CLUSTER
    executor = RayExecutor()
    try:
        assert executor.started_here
        # the start switched Ray's clusters off for itself only: a later ray.init is unaffected
        assert (os.environ.get(switch), ray_constants.ENABLE_RAY_CLUSTER) == before

        @ray.remote(num_cpus=1)
        def pid():
            return os.getpid()

        workers = set(ray.get([pid.remote() for _ in range(4)]))  # workers run, and their servers listen
        procs = _ray_processes()
        assert workers <= {p.pid for p in procs}
        listening = _listening(procs)
        names = {name for name, _, _ in listening}
        assert any("gcs_server" in n for n in names) and any("raylet" in n for n in names), listening
        exposed = [(name, ip, port) for name, ip, port in listening if not _loopback(ip)]
        assert not exposed, f"listening beyond the loopback address: {exposed}"
        assert ray.util.get_node_ip_address() in ("127.0.0.1", "::1")
    finally:
        executor.close()

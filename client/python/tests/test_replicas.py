"""Several replicas behind one TacoClient: round robin over the healthy ones, failover when one
is killed mid-run, and the restarted replica taking requests again. Which replica answered is
read from each server's Prometheus counter of OK OptimizeGains calls."""

from __future__ import annotations

import re
import socket
import time
import urllib.request

import pytest

from taco_client import TacoClient, messages as m
from taco_client.client import balanced_target

from conftest import Server

BUDGET = m.search_budget(uniform_samples=32, perturbations=16, iterations=1)
OK_CALLS = re.compile(r'^taco_requests_total\{(?=[^}]*rpc="OptimizeGains")(?=[^}]*code="OK")[^}]*\} (\S+)$', re.M)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def ok_calls(metrics_port: int) -> int:
    text = urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=5).read().decode()
    return int(sum(float(v) for v in OK_CALLS.findall(text)))


def query():
    return m.vehicle_query(
        "py-replica",
        m.state(velocity=[0.2, 0.0, 0.0], position=[0.0, 0.0, 1.0]),
        lookahead=m.lookahead([[0.05 * k, 0.0, 0.0] for k in range(m.LOOKAHEAD_POINTS)]),
    )


def call_n(client: TacoClient, n: int) -> None:
    for _ in range(n):
        r = client.optimize_gains(query(), budget=BUDGET, timeout=10.0)
        assert len(r.choices) == 1


def test_balanced_target_resolves_names():
    assert balanced_target(["127.0.0.1:1", "127.0.0.2:2"]) == "ipv4:127.0.0.1:1,127.0.0.2:2"
    assert balanced_target(["127.0.0.1:1", "localhost:2"]) in (
        "ipv4:127.0.0.1:1,127.0.0.1:2",  # localhost resolves to IPv4 first on most systems
    ) or socket.getaddrinfo("localhost", 2)[0][0] == socket.AF_INET6
    assert balanced_target(["[::1]:1", "[::1]:2"]) == "ipv6:[::1]:1,[::1]:2"
    with pytest.raises(ValueError, match="HOST:PORT"):
        balanced_target(["127.0.0.1", "127.0.0.1:2"])
    with pytest.raises(ValueError, match="mix IPv4 and IPv6"):
        balanced_target(["127.0.0.1:1", "[::1]:2"])
    with pytest.raises(ValueError, match="at least one"):
        TacoClient(" , ")


def test_three_replicas_one_killed_and_restarted():
    ports = [(free_port(), free_port()) for _ in range(3)]
    servers = [
        Server("--metrics-listen", f"127.0.0.1:{mp}", listen=f"127.0.0.1:{gp}") for gp, mp in ports
    ]
    try:
        addrs = [s.address for s in servers]
        with TacoClient(addrs, timeout=10.0) as c:
            c.wait_ready(timeout=10.0)
            # Health checks bring every replica into the rotation within a moment.
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline:
                call_n(c, 6)
                if all(ok_calls(mp) > 0 for _, mp in ports):
                    break
            before = [ok_calls(mp) for _, mp in ports]
            assert all(n > 0 for n in before), f"not balanced: {before}"

            servers[0].proc.kill()  # SIGKILL: no NOT_SERVING, connections just die
            servers[0].proc.wait()
            call_n(c, 20)  # every call answered by the other two
            after = [ok_calls(mp) for _, mp in ports[1:]]
            assert sum(after) - sum(before[1:]) == 20, (before, after)

            gp, mp = ports[0]
            servers[0] = Server("--metrics-listen", f"127.0.0.1:{mp}", listen=f"127.0.0.1:{gp}")
            deadline = time.monotonic() + 15.0
            while time.monotonic() < deadline and ok_calls(mp) == 0:
                call_n(c, 3)
            assert ok_calls(mp) > 0, "the restarted replica never got a call"
    finally:
        for s in servers:
            if s.proc.poll() is None:
                s.proc.kill()
                s.proc.wait()

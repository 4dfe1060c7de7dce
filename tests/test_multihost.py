"""A cell over two hosts: network namespaces on this machine, joined by a veth pair.

Host A runs the supervisor (its router listens on A's address, TLS with the cell's
certificates and access control), the simulated world's devices and the detector; host B
runs the controller (`vfd node … --connect`). Cutting the link (`ip link set … down`):
the arm stops within its watchdog (no more commands), and once the link's lease runs out
the controller is lost and the run ends `node_lost`. The addresses are TEST-NET-1
(192.0.2.0/24, RFC 5737): only these namespaces have them.

Needs root and network namespaces; skipped with the reason where they are not permitted.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml

from tests.paths import CONFIGS, ROOT

pytestmark = pytest.mark.slow

NS_A, NS_B = f"vfdA{os.getpid() % 10000}", f"vfdB{os.getpid() % 10000}"
ADDR_A, ADDR_B = "192.0.2.1", "192.0.2.2"
VETH_A, VETH_B = f"va{os.getpid() % 10000}", f"vb{os.getpid() % 10000}"


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check)


@pytest.fixture(scope="module")
def hosts():
    if shutil.which("ip") is None:
        pytest.skip("no `ip` command (iproute2)")
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root")
    made = []
    try:
        for ns in (NS_A, NS_B):
            r = _ip("netns", "add", ns, check=False)
            if r.returncode != 0:
                pytest.skip(f"network namespaces not permitted here: {r.stderr.strip()}")
            made.append(ns)
        _ip("link", "add", VETH_A, "type", "veth", "peer", "name", VETH_B)
        _ip("link", "set", VETH_A, "netns", NS_A)
        _ip("link", "set", VETH_B, "netns", NS_B)
        for ns, dev, addr in ((NS_A, VETH_A, ADDR_A), (NS_B, VETH_B, ADDR_B)):
            _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
        yield
    finally:
        for ns in made:
            _ip("netns", "del", ns, check=False)


def _config(tmp_path, port: int):
    cfg = yaml.safe_load((CONFIGS / "mock.yaml").read_text())
    cfg["clock"] = "wall"
    cfg["scenario"] = str(CONFIGS / "scenarios" / "step_3mm.yaml")
    cfg["devices"]["camera"]["params"] = {"width": 160, "height": 120, "fx": 200, "fy": 200}
    cfg["supervisor"] = {"keys_dir": str(tmp_path / "keys"), "start_timeout_s": 120,
                         "listen": f"tls/{ADDR_A}:{port}", "allow_remote": True,
                         "external": ["controller"], "link_lease_ms": 2000}
    path = tmp_path / "two_hosts.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def _in(ns: str, *argv: str, **kw) -> subprocess.Popen:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-m",
                             "vfd_hal.cli.main", *argv], cwd=ROOT, env=env, text=True, **kw)


def test_cutting_the_link_stops_the_arm_and_ends_the_run_node_lost(hosts, tmp_path):
    port = 7450 + os.getpid() % 500
    cfg = _config(tmp_path, port)
    from vfd_hal import keys

    keys.init_keys(tmp_path / "keys", "cell1")
    out = tmp_path / "run"
    sup = _in(NS_A, "run", str(cfg), "--duration", "40", "--out", str(out), "--no-plots",
              stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    node = None
    try:
        deadline = time.monotonic() + 180
        seen = ""
        while "waiting for node(s) controller" not in seen and time.monotonic() < deadline:
            seen += sup.stdout.readline()
        assert "waiting for node(s) controller" in seen, seen
        node = _in(NS_B, "node", str(cfg), "controller", "--connect", f"tls/{ADDR_A}:{port}",
                   stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        while "t =" not in seen and time.monotonic() < deadline:  # the run is going
            seen += sup.stdout.readline()
        time.sleep(3.0)  # in contact, tracking: the controller in B commands the arm in A
        _ip("-n", NS_A, "link", "set", VETH_A, "down")  # the cable is cut
        rest, _ = sup.communicate(timeout=120)
    finally:
        for p in (sup, node):
            if p is not None and p.poll() is None:
                p.kill()
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "node_lost", (s["status"], s["reason"], seen + rest)
    assert "controller" in s["reason"] and sup.returncode == 3
    # before the cut the controller (in B) commanded the arm (in A): over TLS, authorised
    assert any(e["source"] == "controller" and e["kind"] == "contact" for e in s["events"])
    # the cut: commands stop, the arm's watchdog holds it (zero velocity) until the lease
    # declares the controller lost, then the e-stop latches
    watchdogs = [e for e in s["safety"] if e["kind"] == "watchdog"]
    estop = next(e for e in s["safety"] if e["kind"] == "estop")
    assert watchdogs and watchdogs[-1]["t_s"] < estop["t_s"]
    assert estop["t_s"] - watchdogs[-1]["t_s"] < 10.0  # the lease (2 s) plus slack
    wrench = np.loadtxt(out / "wrench.csv", delimiter=",", skiprows=1)
    assert len(wrench) > 200  # the force stream crossed the router from the start

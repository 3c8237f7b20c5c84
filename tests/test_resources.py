"""What a daemon owns, claimed before it starts: ports and a real CAN channel."""

from __future__ import annotations

import copy
import os
from pathlib import Path

import pytest

from can_support import can_demo
from conftest import config_dict, free_ports
from stagectl.config import parse_config
from stagectl.daemon.resources import ResourceBusy, ResourceError, claim, lock_dir, owned


def test_a_real_can_channel_is_owned_and_a_second_claim_is_refused() -> None:
    data = can_demo(1.0, [])
    data["can"].update(interface="socketcan", channel="can7")
    data["can"]["emulator"] = {"enabled": False}
    data["daemon"]["autostart"] = False
    data["web"] = {"enabled": False}
    cfg = parse_config(data)
    assert [r.what for r in owned(cfg)] == ["CAN channel can7 on socketcan (can.channel)"]
    first = claim(cfg)  # no bus is opened: the lock is a file, in $STAGECTL_LOCK_DIR
    lock = lock_dir() / "stagectl-can-socketcan-can7.lock"
    assert lock.parent == Path(os.environ["STAGECTL_LOCK_DIR"]) and lock.read_text() == str(
        os.getpid()
    )
    try:
        with pytest.raises(ResourceBusy, match=r"already running on CAN channel can7"):
            claim(cfg)
    finally:
        first.release()
    claim(cfg).release()  # released: free again


def test_the_virtual_bus_and_kernel_picked_ports_are_owned_by_no_one() -> None:
    data = can_demo(1.0, [])
    data["web"] = {"port": 0, "api_port": 0}
    assert owned(parse_config(data)) == []  # python-can's virtual bus is per process


def test_fixed_ports_are_owned_and_a_bad_host_is_a_config_error() -> None:
    web, api = free_ports(2)
    data = copy.deepcopy(config_dict("sim"))
    data["web"] = {"port": web, "api_port": api, "host": "no-such-host.invalid"}
    cfg = parse_config(data)
    assert [r.field for r in owned(cfg)] == ["web.port", "web.api_port"]
    with pytest.raises(ResourceError, match=r"web.host: cannot resolve"):
        claim(cfg)


def test_a_host_this_machine_cannot_listen_on_is_a_config_error_even_on_port_0() -> None:
    data = copy.deepcopy(config_dict("sim"))
    data["web"] = {"port": 0, "api_port": 0, "host": "192.0.2.77"}  # TEST-NET: not ours
    with pytest.raises(ResourceError, match=r"web.host: cannot listen on 192.0.2.77"):
        claim(parse_config(data))


def test_the_suite_takes_a_worker_fewer_per_daemon_running_beside_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A held port lock is a daemon (its pid in the file); one left behind is not."""
    import fcntl

    import conftest

    monkeypatch.setattr(conftest, "USERS_LOCK_DIR", tmp_path)
    (tmp_path / "stagectl-tcp-8080.lock").write_text("4242")  # a daemon that ended
    assert conftest.daemons_beside() == 0
    held = []
    for port in (9080, 9081):  # one daemon, two ports
        fh = open(tmp_path / f"stagectl-tcp-{port}.lock", "a+")  # noqa: SIM115
        fh.write("777")
        fh.flush()
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        held.append(fh)
    assert conftest.daemons_beside() == 1
    for fh in held:
        fh.close()
    assert conftest.daemons_beside() == 0

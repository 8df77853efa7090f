"""The test harness itself (tests/conftest.py, tests/support.py): ports no two test processes can be handed at
once, and realtime lanes that spread the wall-clock tests evenly."""

from __future__ import annotations

import socket
from pathlib import Path

import pytest

from tests import conftest, support


def ephemeral_low() -> int:
    path = Path("/proc/sys/net/ipv4/ip_local_port_range")
    return int(path.read_text().split()[0]) if path.exists() else 32768


def test_ports_are_distinct_free_and_below_the_ephemeral_range() -> None:
    ports = [support.free_udp_port() for _ in range(20)] + [support.free_tcp_port() for _ in range(20)]
    assert len(set(ports)) == len(ports)
    block = support._port_block()
    lo = support.PORT_BASE + block * support.PORT_BLOCK
    assert all(lo <= p < lo + support.PORT_BLOCK for p in ports), (block, ports)
    assert support.PORT_BASE + support.PORT_BLOCKS * support.PORT_BLOCK <= ephemeral_low()
    for p in ports[:3]:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", p))  # free when handed out


def test_a_port_in_use_is_skipped() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as held:
        p = support.free_udp_port()
        held.bind(("127.0.0.1", p + 1))  # the next one of the block is taken meanwhile
        assert support.free_udp_port() not in (p, p + 1)


@pytest.mark.parametrize("workers", [("gw0", "gw1", "gw2", "gw3"), ("gw0", "gw7", "gw22", "")])
def test_every_worker_has_a_block_of_its_own(monkeypatch: pytest.MonkeyPatch, workers: tuple[str, ...]) -> None:
    blocks = []
    for w in workers:
        monkeypatch.setenv("PYTEST_XDIST_WORKER", w)
        blocks.append(support._port_block())
    assert len(set(blocks)) == len(blocks) and all(0 <= b < support.PORT_BLOCKS for b in blocks), blocks


def test_realtime_lanes_are_balanced_and_cover_every_file() -> None:
    files = sorted(conftest.REALTIME_FILE_S) + ["test_not_in_the_table.py"]
    lane_of = conftest.realtime_lanes(files)
    assert set(lane_of) == set(files) and set(lane_of.values()) == set(range(conftest.REALTIME_LANES))
    load = [0.0] * conftest.REALTIME_LANES
    for f, lane in lane_of.items():
        load[lane] += conftest.REALTIME_FILE_S.get(f, conftest.REALTIME_DEFAULT_S)
    # greedy longest-first: lanes differ by at most the smallest file placed last, here well under 10 %
    assert max(load) - min(load) <= 0.1 * sum(load) / len(load), load


def test_every_realtime_file_of_the_table_exists() -> None:
    here = Path(__file__).parent
    missing = [f for f in [*conftest.REALTIME_FILE_S, *conftest.CPU_FILE_S] if not (here / f).is_file()]
    assert not missing, missing

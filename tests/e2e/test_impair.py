"""The impaired link (tests/e2e/impair.py) does what it says: clean, it carries TCP; with 30 % loss
and 300 ± 200 ms delay, a UDP probe measures that loss and delay and the relay's counters agree;
and Zenoh puts still reach their subscriber over TCP. Counts, with wide tolerances, and delay
bounds the machine's load cannot break (it only adds delay); the figures are printed (-s)."""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from tests.e2e.impair import ImpairedHosts, can_make_impaired_hosts
from tests.helpers import wait_for

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(120)]

PYTHON = sys.executable
LOSS, DELAY_MS, JITTER_MS = 0.30, 300.0, 200.0
PROBES, PROBE_INTERVAL_S = 150, 0.02
PORT = 7450

why_not = can_make_impaired_hosts()
if why_not:
    pytest.skip(why_not, allow_module_level=True)

TCP_ECHO_SERVER = """
import socket, sys
server = socket.create_server((sys.argv[1], int(sys.argv[2])))
print("listening", flush=True)
connection, _ = server.accept()
with connection:
    while data := connection.recv(65536):
        connection.sendall(data)
"""

TCP_ECHO_CLIENT = """
import json, socket, sys
payload = bytes(range(256)) * 400  # 100 kB: many full-size segments, both ways
with socket.create_connection((sys.argv[1], int(sys.argv[2])), timeout=20) as connection:
    connection.sendall(payload)
    connection.shutdown(socket.SHUT_WR)
    echoed = b"".join(iter(lambda: connection.recv(65536), b""))
print(json.dumps({"sent": len(payload), "echoed": len(echoed), "same": echoed == payload}))
"""

# One line a datagram received, with its one-way delay: CLOCK_MONOTONIC is the same in every
# network namespace, so the sender's stamp can be compared with the receiver's.
UDP_ECHO_SERVER = """
import json, socket, sys, time
server = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
server.bind((sys.argv[1], int(sys.argv[2])))
print("listening", flush=True)
while True:
    data, sender = server.recvfrom(2048)
    seq, sent_at = data.split()
    print(json.dumps({"seq": int(seq), "one_way_ms": (time.monotonic() - float(sent_at)) * 1000}), flush=True)
    server.sendto(data, sender)
"""

UDP_PROBE = """
import json, socket, sys, time
address, port, count, interval = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
probe.setblocking(False)
replies = []  # (seq, round trip ms) in the order they came back
def collect():
    while True:
        try:
            data = probe.recv(2048)
        except BlockingIOError:
            return
        seq, sent_at = data.split()
        replies.append((int(seq), (time.monotonic() - float(sent_at)) * 1000))
for seq in range(count):
    probe.sendto(f"{seq} {time.monotonic()}".encode(), (address, port))
    time.sleep(interval)
    collect()
drain_until = time.monotonic() + 2.0  # longer than the worst round trip (2 x 500 ms)
while time.monotonic() < drain_until:
    time.sleep(0.02)
    collect()
print(json.dumps({"sent": count, "replies": replies}))
"""

ZENOH_SUBSCRIBER = """
import json, sys, time, zenoh
listen, key = sys.argv[1], sys.argv[2]
conf = {"mode": "peer", "listen": {"endpoints": [listen]}, "connect": {"endpoints": []}, "scouting": {"multicast": {"enabled": False}}}
session = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
subscriber = session.declare_subscriber(key, lambda sample: print(sample.payload.to_string(), flush=True))
print("listening", flush=True)
while True:
    time.sleep(1)
"""

# Opened on the clean link: with the link impaired, the open handshake often fails within Zenoh's
# default timeouts (2 of 5 tries here: "Unable to connect"), which is not what this test is about.
ZENOH_PUBLISHER = """
import json, os, sys, time, zenoh
connect, key, count, interval, go = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4]), sys.argv[5]
conf = {"mode": "client", "connect": {"endpoints": [connect]}, "scouting": {"multicast": {"enabled": False}}}
session = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
publisher = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
while not publisher.matching_status.matching:  # puts before a subscriber is known are dropped
    time.sleep(0.05)
print("matched", flush=True)
while not os.path.exists(go):  # the test impairs the link, then lets the puts go
    time.sleep(0.05)
for seq in range(count):
    publisher.put(str(seq))
    time.sleep(interval)
print("sent", count, flush=True)
while True:
    time.sleep(1)
"""


@pytest.fixture
def hosts(tmp_path):
    with ImpairedHosts(seed=20110509, log_dir=tmp_path) as made:
        yield made
    # destroy() removed both namespaces and, with the relay, both TUN devices.
    assert not {made.robot, made.tether} & set(subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.split()), "a namespace is left"
    for interface in (made.robot_if, made.tether_if):
        assert subprocess.run(["ip", "link", "show", interface], capture_output=True).returncode != 0, f"TUN {interface} is left"


def start_server(hosts: ImpairedHosts, namespace: str, script: str, args: list[str], log: Path) -> None:
    """Start a script in a namespace (destroy() ends it) and wait until it prints 'listening'."""
    process = hosts.popen(namespace, [PYTHON, "-c", script, *args], log)
    assert wait_for_line(log, "listening", process), log.read_text()


def wait_for_line(path: Path, text: str, process, timeout: float = 30.0) -> bool:
    """Whether the process printed the text, waiting until it does, ends or the timeout passes."""

    def printed() -> bool:
        return path.exists() and text in path.read_text()

    wait_for(lambda: printed() or process.poll() is not None, timeout, 0.05)
    return printed()


def difference(after: dict, before: dict) -> dict:
    """The relay's counters between two readings, per direction."""
    return {way: {key: after[way][key] - before[way][key] for key in after[way]} for way in ("robot_to_tether", "tether_to_robot")}


def test_a_clean_link_carries_a_tcp_echo(hosts, tmp_path):
    start_server(hosts, hosts.robot, TCP_ECHO_SERVER, [hosts.robot_addr, str(PORT)], tmp_path / "tcp-echo.log")
    done = hosts.run(hosts.tether, [PYTHON, "-c", TCP_ECHO_CLIENT, hosts.robot_addr, str(PORT)], timeout=30)
    assert done.returncode == 0, done.stderr
    echo = json.loads(done.stdout)
    counted = hosts.stats()
    print(f"clean link: TCP echo of {echo['sent']} bytes, {echo['echoed']} back; relay {counted}")
    assert echo["same"], "the echo came back different"
    for way in ("robot_to_tether", "tether_to_robot"):
        assert counted[way]["dropped"] == 0 and counted[way]["delivered"] == counted[way]["seen"] > 0


def test_b_udp_probe_measures_the_loss_and_delay_the_relay_counts(hosts, tmp_path):
    server_log = tmp_path / "udp-echo.log"
    start_server(hosts, hosts.robot, UDP_ECHO_SERVER, [hosts.robot_addr, str(PORT)], server_log)
    hosts.impair(loss=LOSS, delay_ms=DELAY_MS, jitter_ms=JITTER_MS)
    before = hosts.stats()
    done = hosts.run(hosts.tether, [PYTHON, "-c", UDP_PROBE, hosts.robot_addr, str(PORT), str(PROBES), str(PROBE_INTERVAL_S)], timeout=60)
    assert done.returncode == 0, done.stderr
    counted = difference(hosts.stats(), before)
    probe = json.loads(done.stdout)
    arrived = [json.loads(line) for line in server_log.read_text().splitlines() if line.startswith("{")]
    figures = probe_figures(probe, arrived)
    print(f"impaired link, loss {LOSS}, delay {DELAY_MS} ± {JITTER_MS} ms: {json.dumps(figures)}; relay {json.dumps(counted)}")
    # Loss: 150 probes, so one standard deviation is about 4 points; these bounds are 3.5 to 4.
    assert 0.15 <= figures["one_way_loss"] <= 0.45
    assert 0.33 <= figures["round_trip_loss"] <= 0.69
    # The relay never delivers sooner than delay - jitter; later only by the machine's own load.
    assert figures["one_way_ms"]["min"] >= DELAY_MS - JITTER_MS - 1
    assert figures["round_trip_ms"]["min"] >= 2 * (DELAY_MS - JITTER_MS) - 1
    assert DELAY_MS - JITTER_MS <= figures["one_way_ms"]["median"] <= DELAY_MS + JITTER_MS + 500
    assert figures["reordered_replies"] > 0, "per-packet delays should reorder packets 20 ms apart"
    # The relay counted the same packets the probe saw (nothing else crosses: IPv6 is off).
    outward, back = counted["tether_to_robot"], counted["robot_to_tether"]
    assert abs(outward["seen"] - PROBES) <= 2 and abs(outward["delivered"] - len(arrived)) <= 2
    assert abs(back["seen"] - len(arrived)) <= 2 and abs(back["delivered"] - len(probe["replies"])) <= 2
    assert outward["in_flight"] == back["in_flight"] == 0
    # Cleared at run time, the same link loses nothing again.
    assert hosts.clear()["impairment"]["loss"] == 0
    again = hosts.run(hosts.tether, [PYTHON, "-c", UDP_PROBE, hosts.robot_addr, str(PORT), "20", str(PROBE_INTERVAL_S)], timeout=60)
    assert len(json.loads(again.stdout)["replies"]) == 20, again.stdout


def probe_figures(probe: dict, arrived: list[dict]) -> dict:
    """Loss and delay as the probe measured them, from its replies and the server's arrivals."""
    replies = probe["replies"]

    def summary(values: list[float]) -> dict:
        return {"min": round(min(values), 1), "median": round(statistics.median(values), 1), "max": round(max(values), 1)}

    order = [seq for seq, _ in replies]
    return {
        "sent": probe["sent"],
        "arrived": len(arrived),
        "replies": len(replies),
        "one_way_loss": round(1 - len(arrived) / probe["sent"], 3),
        "round_trip_loss": round(1 - len(replies) / probe["sent"], 3),
        "one_way_ms": summary([a["one_way_ms"] for a in arrived]),
        "round_trip_ms": summary([rtt for _, rtt in replies]),
        "reordered_replies": sum(1 for earlier, later in zip(order, order[1:]) if later < earlier),
    }


ZENOH_PUTS, ZENOH_PUT_INTERVAL_S = 40, 0.25
ZENOH_BUDGET_S = 35.0  # the puts take 10 s; TCP needs the rest to repair what the link loses


def test_c_zenoh_puts_reach_the_subscriber_over_tcp_across_the_impaired_link(hosts, tmp_path):
    key, endpoint = f"impair/{uuid.uuid4().hex[:6]}", f"tcp/{hosts.robot_addr}:{PORT}"
    subscriber_log, publisher_log, go = tmp_path / "zenoh-subscriber.log", tmp_path / "zenoh-publisher.log", tmp_path / "go"
    start_server(hosts, hosts.robot, ZENOH_SUBSCRIBER, [endpoint, key], subscriber_log)
    publisher = hosts.popen(hosts.tether, [PYTHON, "-c", ZENOH_PUBLISHER, endpoint, key, str(ZENOH_PUTS), str(ZENOH_PUT_INTERVAL_S), str(go)], publisher_log)
    assert wait_for_line(publisher_log, "matched", publisher), publisher_log.read_text()
    hosts.impair(loss=LOSS, delay_ms=DELAY_MS, jitter_ms=JITTER_MS)
    before = hosts.stats()
    go.touch()

    def delivered() -> set[int]:
        return {int(line) for line in subscriber_log.read_text().split() if line.isdigit()}

    deadline = time.monotonic() + ZENOH_BUDGET_S
    while time.monotonic() < deadline and len(delivered()) < ZENOH_PUTS and publisher.poll() is None:
        time.sleep(0.2)
    got, counted = delivered(), difference(hosts.stats(), before)
    print(f"zenoh over the impaired link: {len(got)} of {ZENOH_PUTS} puts delivered; relay {json.dumps(counted)}")
    assert publisher.poll() is None, publisher_log.read_text()
    assert counted["tether_to_robot"]["dropped"] > 0, "the puts crossed a link that lost nothing"
    # TCP under Zenoh repairs the loss: every put arrives, unless the session itself dropped
    # (then the rest is lost, by design); most must arrive.
    assert len(got) >= ZENOH_PUTS // 2, f"only {sorted(got)} arrived: {subscriber_log.read_text()[-2000:]}"

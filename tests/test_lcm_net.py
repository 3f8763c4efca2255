"""The twin's network guard: which URLs leave the host, and telling two publishers of a channel apart."""

from __future__ import annotations

import struct
import time

import pytest

from lcm_types.channels import LEG_DATA, STATE_ESTIMATOR
from sim_twin.lcm_net import LcmUrl, PublisherWatch, SenderTracker, network_refusal, parse_packet


@pytest.mark.parametrize("url", ["memq://", "udpm://239.255.76.67:7667?ttl=0", "udpm://239.255.76.67:7667",
                                 "udpm://", "file:///tmp/x.lcmlog?mode=r", "tcpq://localhost:7700"])
def test_host_only_urls_pass(url):
    assert network_refusal(url) is None


@pytest.mark.parametrize("url", ["udpm://239.255.76.67:7667?ttl=255", "udpm://239.255.76.67:7667?ttl=1",
                                 "mpudpm://239.255.76.67:7667?ttl=32"])
def test_a_ttl_above_zero_is_refused_in_one_line_unless_allowed(url):
    reason = network_refusal(url)
    assert reason is not None and "\\n" not in reason and "--allow-network" in reason and "ttl=" in reason
    assert network_refusal(url, allow_network=True) is None


def test_no_url_is_what_lcm_would_use(monkeypatch):
    monkeypatch.delenv("LCM_DEFAULT_URL", raising=False)
    assert network_refusal(None) is None  # LCM's default: ttl=0
    monkeypatch.setenv("LCM_DEFAULT_URL", "udpm://239.255.76.67:7667?ttl=255")  # what robot.md has users export
    assert "ttl=255" in network_refusal(None)


def test_a_bad_url_or_ttl_is_refused():
    assert network_refusal("239.255.76.67:7667").startswith("bad LCM URL")
    assert "ttl=lots" in network_refusal("udpm://239.255.76.67:7667?ttl=lots")


@pytest.mark.parametrize("ttl", ["-1", "256", " 0", "+0", "00", "0x0", ""])
def test_only_ttl_0_or_no_ttl_stays_on_the_host(ttl):
    # LCM turns ttl=-1 into 255; whatever is not exactly 0 is not host-only
    url = f"udpm://239.255.76.67:7667?ttl={ttl}"
    reason = network_refusal(url)
    assert reason is not None and "--allow-network" in reason and "\n" not in reason, ttl
    assert network_refusal(url, allow_network=True) is None
    assert network_refusal("udpm://239.255.76.67:7667?ttl=0") is None
    assert network_refusal("udpm://239.255.76.67:7667?recv_buf_size=2097152") is None  # no ttl: LCM's 0


def test_url_parts():
    u = LcmUrl.parse("udpm://239.255.1.2:7000?ttl=3&recv_buf_size=100")
    assert (u.provider, u.ttl, u.group_port, u.options["recv_buf_size"]) == ("udpm", 3, ("239.255.1.2", 7000), "100")
    assert LcmUrl.parse("udpm://").group_port == ("239.255.76.67", 7667)


def test_parse_packet():
    short = struct.pack(">II", 0x4C433032, 41) + b"leg_control_data\0" + b"payload"
    assert parse_packet(short) == (41, LEG_DATA)
    first = struct.pack(">IIIIHH", 0x4C433033, 42, 100000, 0, 0, 2) + b"big\0" + b"x" * 10
    later = struct.pack(">IIIIHH", 0x4C433033, 42, 100000, 60000, 1, 2) + b"x" * 10
    assert parse_packet(first) == (42, "big") and parse_packet(later) == (42, None)
    assert parse_packet(b"LC01abcdchannel\0") is None and parse_packet(b"xx") is None


def test_sender_tracker_counts_senders_active_in_the_window():
    t = SenderTracker(window=0.25)
    t.observe(LEG_DATA, ("10.0.0.2", 5000), 0.0)
    t.observe(LEG_DATA, ("10.0.0.2", 5000), 0.1)
    assert t.senders(LEG_DATA, 0.2) == [("10.0.0.2", 5000)]
    t.observe(LEG_DATA, ("10.0.0.9", 6000), 0.2)  # a twin joins
    assert len(t.senders(LEG_DATA, 0.3)) == 2
    assert t.senders(LEG_DATA, 0.4) == [("10.0.0.9", 6000)]  # the first went quiet (restarted)
    assert t.senders(STATE_ESTIMATOR, 0.3) == []


def test_no_watch_without_udpm():
    assert PublisherWatch.open("memq://") is None
    with pytest.raises(ValueError):
        PublisherWatch("memq://")


@pytest.mark.netns
def test_the_watch_sees_a_second_publisher_of_leg_control_data(netns_url):
    import lcm

    with PublisherWatch.open(netns_url) as watch:
        robot, twin, listener = lcm.LCM(netns_url), lcm.LCM(netns_url), lcm.LCM(netns_url)
        got = []
        listener.subscribe(LEG_DATA, lambda c, d: got.append(d))
        for _ in range(5):
            robot.publish(LEG_DATA, b"r" * 240)
            robot.publish(STATE_ESTIMATOR, b"s" * 88)
            time.sleep(0.002)
        time.sleep(0.02)
        watch.poll()
        assert len(watch.publishers()) == 1 and watch.second_publisher() is None
        for _ in range(5):
            twin.publish(LEG_DATA, b"t" * 240)
            time.sleep(0.002)
        time.sleep(0.02)
        watch.poll()
        assert len(watch.publishers()) == 2 and "2 publishers of leg_control_data" in watch.second_publisher()
        assert watch.publishers(STATE_ESTIMATOR) == []  # not watched
        while listener.handle_timeout(10) > 0:
            pass
        assert len(got) == 10  # LCM's own subscriber still gets every message


@pytest.mark.parametrize("words", [["twin"], ["replay", "missing.lcmlog", "--republish"]])
@pytest.mark.parametrize("ttl", ["-1", "256", " 0"])
def test_commands_that_publish_robot_state_refuse_a_ttl_that_is_not_0(monkeypatch, capsys, words, ttl):
    import sys

    from eat_deploy import cli
    from eat_deploy.exit_codes import ExitCode

    monkeypatch.setattr(sys, "argv", ["eat-deploy", *words, "--lcm-url", f"udpm://239.255.76.67:7667?ttl={ttl}"])
    with pytest.raises(SystemExit) as exc:
        cli.main()
    lines = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == ExitCode.USAGE and len(lines) == 1 and "--allow-network" in lines[0], lines

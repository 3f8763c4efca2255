"""Shared test set-up: udpm tests run only inside the private network namespace."""

from __future__ import annotations

import os
import signal

import pytest

# A run started in the background (`nohup ... &`) inherits SIGINT as ignored, and so would every
# process the tests start; the tests stop their children (twin, lcm-logger) with SIGINT, so give
# SIGINT back its default meaning here, before any child is spawned.
signal.signal(signal.SIGINT, signal.default_int_handler)

IN_NETNS = os.environ.get("EAT_NETNS") == "1"
#: the LCM URL every multi-process test uses; it only ever exists inside scripts/netns-run
NETNS_URL = "udpm://239.255.76.67:7667?ttl=0"


def pytest_collection_modifyitems(config, items):
    skip = pytest.mark.skip(reason="udpm test: run inside scripts/netns-run (private network namespace)")
    for item in items:
        if "netns" in item.keywords and not IN_NETNS:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def dataset(tmp_path_factory):
    """A tiny synthetic expert dataset (3 trajectories x 80 steps) for the training tests (read-only)."""
    from eat_deploy.learning.synthetic import make_dataset

    return make_dataset(tmp_path_factory.mktemp("data") / "tiny.h5", trajectories=3, steps=80)


@pytest.fixture
def netns_url(monkeypatch) -> str:
    """LCM URL for multi-process tests; set as $LCM_DEFAULT_URL for child processes too."""
    assert IN_NETNS, "udpm outside the private namespace"
    monkeypatch.setenv("LCM_DEFAULT_URL", NETNS_URL)
    return NETNS_URL

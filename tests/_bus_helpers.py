"""What the bus tests share: the private network namespace fixture and a port on simulated time."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from _hostnet import NetnsUnavailableError, private_netns


@pytest.fixture
def netns() -> Iterator[str]:
    """A private network namespace with multicast on its loopback only, deleted afterwards (a skip where none can
    be made: not root, no iproute2). A module takes it with `netns = _bus_helpers.netns`."""
    try:
        with private_netns("rtctrl-test") as name:
            yield name
    except NetnsUnavailableError as e:
        pytest.skip(str(e))

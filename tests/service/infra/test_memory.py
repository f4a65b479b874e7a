"""glibc's mmap threshold is fixed where the C library is glibc (the effect on a real server's
RSS is tests/reliability/test_connections_and_limits.py's)."""

import platform

import pytest

from service.infra.memory import map_large_buffers


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt's threshold is glibc's")
def test_the_threshold_is_set_on_glibc():
    assert map_large_buffers() is True

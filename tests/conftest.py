"""Shared fixtures. tests/ has no __init__.py and runs with --import-mode=importlib, so the
installed ``pdlor`` is what is tested, never the repository folders by accident."""

from __future__ import annotations

import socket

import pytest


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def tcp_port() -> int:
    """A free TCP port on 127.0.0.1."""
    return free_tcp_port()


@pytest.fixture(scope="session")
def ur10():
    from pdlor.kinematics import UR10Kinematics

    return UR10Kinematics()

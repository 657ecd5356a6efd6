"""Shared fixtures. Tests run inside the workspace environment (make test sources env.sh)."""

import os
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
WS = os.path.join(ROOT, "ros2_ws")


@pytest.fixture(scope="session")
def root() -> str:
    return ROOT


@pytest.fixture(scope="session")
def paper():
    from slip_core.params import PAPER_2D

    return PAPER_2D


def pytest_report_header(config):
    return f"slip-stack tests, python {sys.version.split()[0]}, workspace {WS}"

"""Shared fixtures. Tests run inside the workspace environment (``make test`` sources env.sh)."""

import os
import random
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
WS = os.path.join(ROOT, "ros2_ws")
HELPERS = os.path.join(ROOT, "tests", "helpers")
MODELS = os.path.join(ROOT, "models")

# Every ROS process a test starts inherits this: a domain of its own, discovery on loopback only.
os.environ.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(1, 101)))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(scope="session")
def root() -> str:
    return ROOT


@pytest.fixture(scope="session")
def models_dir() -> str:
    return MODELS


@pytest.fixture(scope="session")
def paper():
    from slip_core.physics.params import PAPER_2D

    return PAPER_2D


def pytest_report_header(config):
    return (f"slip-stack tests, python {sys.version.split()[0]}, workspace {WS}, "
            f"ROS_DOMAIN_ID={os.environ['ROS_DOMAIN_ID']}")

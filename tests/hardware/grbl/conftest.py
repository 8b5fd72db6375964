"""Shared by the GRBL driver tests: the fake GRBL 1.1 board on a real pseudo-terminal and a driver on it."""

import pytest
from grbl_helpers import FAST

from hardware.grbl.config import GrblConfig
from hardware.grbl.driver import GrblRobot
from hardware.grbl.fake import FakeGrbl


@pytest.fixture
def fake():
    with FakeGrbl() as board:
        yield board


@pytest.fixture
def robot(fake):
    robot = GrblRobot(fake.port, GrblConfig(**FAST))
    robot.connect()
    yield robot
    robot.disconnect()

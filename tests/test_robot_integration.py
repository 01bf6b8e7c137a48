"""Opt-in: the driver against an external grblHAL simulator binary.

Set NAVIGATOR_GRBLHAL_SIM to the binary (grblHAL_sim). It talks over stdin/stdout, so it
sits behind socat's `EXEC:` with `pty,raw,echo=0`; `-t 1` runs in real time, `-e FILE`
sets its EEPROM file, `-n` skips waiting for a connection. It ignores SIGTERM: the whole
process group is ended with SIGKILL. It may print its banner before we open the port, so
the driver always sends a soft reset first (connect()).
"""

import os
import shutil
import signal
import subprocess
import time

import pytest

from navigator.errors import RobotError
from navigator.robot.base import AxisPositions
from navigator.robot.config import load_config
from navigator.robot.driver import GrblHalRobot

SIM = os.environ.get("NAVIGATOR_GRBLHAL_SIM")
pytestmark = [pytest.mark.integration,
              pytest.mark.skipif(not SIM, reason="set NAVIGATOR_GRBLHAL_SIM to a grblHAL "
                                 "simulator binary to run")]


@pytest.fixture
def grblhal_pty(tmp_path):
    if shutil.which("socat") is None:
        pytest.fail("socat is needed for the grblHAL simulator test (apt-get install socat)")
    link = tmp_path / "grblhal.pty"
    eeprom = tmp_path / "eeprom.bin"
    proc = subprocess.Popen(
        ["socat", f"PTY,link={link},raw,echo=0",
         f"EXEC:{SIM} -t 1 -n -e {eeprom},pty,raw,echo=0"],
        start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 10
    while not link.exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    try:
        assert link.exists(), f"socat did not create {link}: {proc.stderr.read1(2000) if proc.poll() is not None else ''}"
        yield str(link)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the simulator ignores SIGTERM
        proc.wait(timeout=5)


def test_driver_talks_to_the_external_grblhal_simulator(grblhal_pty):
    cfg = load_config().with_(connect_s=10.0, command_s=10.0)
    robot = GrblHalRobot(cfg, grblhal_pty)
    try:
        robot.connect()
    except RobotError as err:
        # A simulator build without A and B axes must be refused, naming what is missing.
        assert "refusing to connect" in str(err) and "(A)" in str(err)
        return
    try:
        assert robot.build_info.version
        st = robot.status()
        assert st.state in ("Idle", "Alarm")
        if st.state == "Alarm":
            robot.unlock()
        target = AxisPositions(guidewire_insertion_mm=1.0, guidewire_rotation_deg=5.0)
        robot.move(target, "integration-1")
        assert robot.wait_idle(robot.last_move_s * 3 + 10).positions == target
    finally:
        robot.close()

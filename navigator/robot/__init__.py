"""The robot link: the 4-DOF robot over serial in the grblHAL G-code dialect.

`open_robot("serial:/dev/ttyACM0" | "sim" | "none")` gives a `Robot`; positions are
`AxisPositions` (mm, deg). The driver is `robot.driver`, the simulated controller
`robot.simulator`, the protocol parsers `robot.protocol`.
"""

from navigator.robot.base import AxisPositions, Event, MotionRefused, Robot, RobotStatus, open_robot

__all__ = ["AxisPositions", "Event", "MotionRefused", "Robot", "RobotStatus", "open_robot"]

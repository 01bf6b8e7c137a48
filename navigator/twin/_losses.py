"""Base-to-tip transmission of one axis: slip, stick-slip, backlash, wind-up (mm, degrees).

Each class keeps the state of one axis between calls, so the output depends on the
history of commands, as a real drive train does. With all losses zero the output equals
the commanded position.
"""

from __future__ import annotations

import math


class InsertionTransmission:
    """Commanded base insertion (mm) -> insertion the tool really slid into the anatomy.

    The drive slips a fraction `slip` of every increment (rollers); the tool stores the rest
    as push/pull until it exceeds `stick_mm` (static friction), then slides, keeping
    `kinetic_mm` stored (kinetic friction): stick-slip, and a dead band on reversal.
    """

    def __init__(self, slip: float, stick_mm: float, kinetic_mm: float):
        self.slip, self.stick_mm, self.kinetic_mm = slip, stick_mm, kinetic_mm
        self.commanded = 0.0  # last commanded base position (mm)
        self.base = 0.0  # base position after drive slip (mm)
        self.tool = 0.0  # insertion the tool has slid (mm)

    def update(self, commanded_mm: float, friction_scale: float = 1.0) -> float:
        self.base += (commanded_mm - self.commanded) * (1.0 - self.slip)
        self.commanded = commanded_mm
        stored = self.base - self.tool
        stick, kinetic = self.stick_mm * friction_scale, self.kinetic_mm * friction_scale
        if stored > stick:
            self.tool = self.base - kinetic
        elif stored < -stick:
            self.tool = self.base + kinetic
        return self.tool


class RotationTransmission:
    """Commanded base rotation (deg) -> rotation of the tip's bend plane (deg).

    Backlash: a dead band `backlash_deg` wide that must be crossed on every reversal.
    Wind-up: the shaft twists until the torque overcomes the wall friction (`windup_deg`),
    then the tip turns keeping `windup_kinetic_deg` of twist. Transmission: gain and a
    two-per-turn non-linearity of amplitude `whip_deg` (a bent shaft turns unevenly).
    """

    def __init__(self, backlash_deg: float, windup_deg: float, windup_kinetic_deg: float,
                 gain: float, whip_deg: float):
        self.backlash_deg, self.windup_deg = backlash_deg, windup_deg
        self.windup_kinetic_deg, self.gain, self.whip_deg = windup_kinetic_deg, gain, whip_deg
        self.gear = 0.0  # shaft base angle after backlash (deg)
        self.turned = 0.0  # angle the distal shaft has turned (deg)

    def update(self, commanded_deg: float, friction_scale: float = 1.0,
               whip_scale: float = 1.0) -> float:
        half = 0.5 * self.backlash_deg
        if commanded_deg - self.gear > half:
            self.gear = commanded_deg - half
        elif self.gear - commanded_deg > half:
            self.gear = commanded_deg + half
        twist = self.gear - self.turned
        stick = self.windup_deg * friction_scale
        kinetic = self.windup_kinetic_deg * friction_scale
        if twist > stick:
            self.turned = self.gear - kinetic
        elif twist < -stick:
            self.turned = self.gear + kinetic
        phi = math.radians(self.turned)
        return self.gain * self.turned + self.whip_deg * whip_scale * math.sin(2.0 * phi)

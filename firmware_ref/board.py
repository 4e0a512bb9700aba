"""The board's wiring as the firmware sees it: every HAL handle it needs, by role.

The emulator's simulated board and a unit test's fakes both hand the firmware one
:class:`BoardIO`; pin numbers and I2C addresses here are the robot's (docs/hardware.md).
"""

from __future__ import annotations

from dataclasses import dataclass

from firmware_ref.hal import (
    Clock,
    DigitalIn,
    DigitalOut,
    EchoTimer,
    Flash,
    I2CBus,
    PulseCounter,
    PwmOut,
)

# I2C addresses on the board's bus (I2C_NUM_0, 400 kHz)
MCP23017_ADDR = 0x20
INA219_ADDR = 0x40
BNO055_ADDR = 0x28

# MCP23017 port A inputs (pull-ups on; all four lines are active low)
MCP_PIN_NFAULT_DRV0 = 0  # GPA0: DRV8833 #0 nFAULT (front motors FL, FR)
MCP_PIN_NFAULT_DRV1 = 1  # GPA1: DRV8833 #1 nFAULT (rear motors RL, RR)
MCP_PIN_RELAY_FB_K1 = 2  # GPA2: relay K1 mirror contact
MCP_PIN_RELAY_FB_K2 = 3  # GPA3: relay K2 mirror contact

# ESP32-S3 GPIOs
GPIO_ESTOP_BUTTON = 4  # E-stop button contact, pull-up; see docs/hardware.md for polarity
GPIO_RELAY_K1 = 5
GPIO_RELAY_K2 = 6
GPIO_DRV_NSLEEP = 7
GPIO_I2C_SDA = 8
GPIO_I2C_SCL = 9
GPIO_US_TRIG = 10
GPIO_US_ECHO = 11
# LEDC PWM pins, (IN1, IN2) per motor FL, FR, RL, RR
GPIO_MOTOR_PWM = ((12, 13), (14, 15), (16, 17), (18, 21))
# PCNT encoder inputs, (A, B) per motor FL, FR, RL, RR
GPIO_ENCODER = ((35, 36), (37, 38), (39, 40), (41, 42))


@dataclass(frozen=True)
class MotorPins:
    in1: PwmOut
    in2: PwmOut


@dataclass(frozen=True)
class BoardIO:
    clock: Clock
    i2c: I2CBus
    estop_button: DigitalIn
    relay_coils: tuple[DigitalOut, DigitalOut]
    driver_nsleep: DigitalOut
    motors: tuple[MotorPins, MotorPins, MotorPins, MotorPins]  # FL, FR, RL, RR
    encoders: tuple[PulseCounter, PulseCounter, PulseCounter, PulseCounter]
    ultrasonic: EchoTimer
    flash: Flash

"""MCP23017 driver: the four active-low status lines on port A (nFAULT x2, relay mirrors x2).

Knows the bank-0 register map and the board's line polarity; it does not decide what a fault
means (bus errors and a chip that lost its configuration both surface as ``OSError``).

Polarity chain, per line (pin map in firmware_ref.board, docs/hardware.md):

* nFAULT (GPA0/GPA1): DRV8833 open drain, pulled up by GPPU. Fault -> pin low -> IPOL=1
  inverts -> GPIO bit 1 -> ``nfault_drvN = True`` ("fault active").
* relay mirror (GPA2/GPA3): the force-guided NC mirror contact shorts the pin to GND while
  the relay is released. Coil energised -> mirror opens -> pull-up -> pin high -> IPOL=0 ->
  GPIO bit 1 -> ``relay_fb_kN = True`` ("contact says the relay is energised / closed").
  A broken feedback wire therefore reads "energised", which a released channel exposes.
"""

from __future__ import annotations

import errno
from dataclasses import dataclass

from firmware_ref.board import (
    MCP23017_ADDR,
    MCP_PIN_NFAULT_DRV0,
    MCP_PIN_NFAULT_DRV1,
    MCP_PIN_RELAY_FB_K1,
    MCP_PIN_RELAY_FB_K2,
)
from firmware_ref.hal import I2CBus

REG_IODIRA = 0x00
REG_IODIRB = 0x01
REG_IPOLA = 0x02
REG_GPINTENA = 0x04
REG_IOCON = 0x0A
REG_GPPUA = 0x0C
REG_GPPUB = 0x0D
REG_GPIOA = 0x12

# Every port-A pin is an input; unused ones get pull-ups too so they never float.
IODIRA_VALUE = 0xFF
GPPUA_VALUE = 0xFF
IPOLA_VALUE = (1 << MCP_PIN_NFAULT_DRV0) | (1 << MCP_PIN_NFAULT_DRV1)
IOCON_VALUE = 0x00  # bank 0, sequential addressing on: one block read covers the config


class Mcp23017ConfigLost(OSError):
    """The expander no longer holds the configuration written at init (it was reset)."""

    def __init__(self, detail: str) -> None:
        super().__init__(
            errno.EIO,
            f"MCP23017 lost its configuration ({detail}); it was re-initialised, "
            "treat this cycle's inputs as failed",
        )


@dataclass(frozen=True)
class McpInputs:
    """One read of the four status lines, already in "is it asserted" terms."""

    nfault_drv0: bool  # True: DRV8833 #0 (FL, FR) reports a fault
    nfault_drv1: bool  # True: DRV8833 #1 (RL, RR) reports a fault
    relay_fb_k1: bool  # True: K1's mirror contact says the relay is energised (closed)
    relay_fb_k2: bool  # True: K2's mirror contact says the relay is energised (closed)
    gpioa: int  # the raw GPIOA register value, for logs


class Mcp23017:
    """The status-input expander at ``address`` on ``bus``."""

    def __init__(self, bus: I2CBus, address: int = MCP23017_ADDR) -> None:
        self.bus = bus
        self.address = address

    def init(self) -> None:
        """Write IOCON, IODIRA, IPOLA, GPPUA (and pull-ups on unused port B); raises OSError."""
        self.bus.write_byte_data(self.address, REG_IOCON, IOCON_VALUE)
        self.bus.write_byte_data(self.address, REG_IODIRA, IODIRA_VALUE)
        self.bus.write_byte_data(self.address, REG_IODIRB, 0xFF)
        self.bus.write_byte_data(self.address, REG_IPOLA, IPOLA_VALUE)
        self.bus.write_byte_data(self.address, REG_GPINTENA, 0x00)
        self.bus.write_byte_data(self.address, REG_GPPUA, GPPUA_VALUE)
        self.bus.write_byte_data(self.address, REG_GPPUB, 0xFF)

    def read_inputs(self) -> McpInputs:
        """Read the four lines; raises OSError on a bus error or a reset chip.

        One sequential read from IODIRA to GPIOA also returns IODIRA, IPOLA and GPPUA, so a
        chip reset by a brown-out (IPOL and pull-ups back at their defaults) is caught in the
        same transfer that reads the lines, instead of silently flipping their meaning.
        """
        block = self.bus.read_i2c_block_data(self.address, REG_IODIRA, REG_GPIOA + 1)
        iodira, ipola, gppua = block[REG_IODIRA], block[REG_IPOLA], block[REG_GPPUA]
        if (iodira, ipola, gppua) != (IODIRA_VALUE, IPOLA_VALUE, GPPUA_VALUE):
            detail = f"IODIRA=0x{iodira:02x} IPOLA=0x{ipola:02x} GPPUA=0x{gppua:02x}"
            self.init()
            raise Mcp23017ConfigLost(detail)
        gpioa = block[REG_GPIOA]
        return McpInputs(
            nfault_drv0=bool(gpioa >> MCP_PIN_NFAULT_DRV0 & 1),
            nfault_drv1=bool(gpioa >> MCP_PIN_NFAULT_DRV1 & 1),
            relay_fb_k1=bool(gpioa >> MCP_PIN_RELAY_FB_K1 & 1),
            relay_fb_k2=bool(gpioa >> MCP_PIN_RELAY_FB_K2 & 1),
            gpioa=gpioa,
        )

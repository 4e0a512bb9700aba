"""The robot's whole network side in one sans-I/O object: DTLS 5684, command 8888, telemetry 9999.

It wires one authority model and one dispatcher behind all channels, so rules cannot drift
apart between ports; a host (rig.emulator.net_host) owns sockets and time and calls it.
It knows nothing of sockets, threads or the bench.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

from firmware_ref.config import FirmwareConfig
from firmware_ref.hal import US_PER_S, Clock
from firmware_ref.net import control_proto as cp
from firmware_ref.net.authority import AuthorityConfig, AuthorityManager
from firmware_ref.net.control_interface import ControlTarget, build_telemetry
from firmware_ref.net.dispatch import ControlDispatcher
from firmware_ref.net.dtls_server import Address, Datagram, DtlsServer, DtlsServerConfig
from firmware_ref.net.udp_plain import (
    DEFAULT_TELEMETRY_PERIOD_US,
    PlaintextControl,
    TelemetryStream,
)
from firmware_ref.settings import PersistedSettings


@dataclass(frozen=True)
class NetConfig:
    allow_plaintext_ctrl: bool = False  # CONFIG_ROBOT_ALLOW_PLAINTEXT_CTRL
    authority: AuthorityConfig = field(default_factory=AuthorityConfig)
    dtls: DtlsServerConfig = field(default_factory=DtlsServerConfig)
    udp_telemetry_period_us: int = DEFAULT_TELEMETRY_PERIOD_US

    @classmethod
    def from_firmware(
        cls, config: FirmwareConfig, allowlist: tuple[str, ...] | None = None
    ) -> NetConfig:
        """The channel options of the firmware's sdkconfig-driven config, plus the NVS
        operator allow-list (``PersistedSettings.allowlist``; None = no list)."""
        period_us = US_PER_S // config.telemetry_rate_hz
        return cls(
            allow_plaintext_ctrl=config.allow_plaintext_ctrl,
            authority=AuthorityConfig(
                idle_timeout_us=config.authority_idle_timeout_us,
                resume_window_us=config.dtls_resume_window_us,
                allowlist=None if allowlist is None else frozenset(allowlist),
            ),
            dtls=DtlsServerConfig(
                max_sessions=config.dtls_max_sessions,
                max_handshakes=min(2, config.dtls_max_sessions),
                telemetry_period_us=period_us,
            ),
            udp_telemetry_period_us=period_us,
        )


@dataclass
class NetPoll:
    dtls: list[Datagram]  # to send from the DTLS socket
    telemetry: bytes | None  # to send from the telemetry socket to the 9999 destination


class NetStack:
    """Authority + dispatcher + DTLS server (when provisioned) + plaintext + telemetry."""

    def __init__(
        self,
        clock: Clock,
        target: ControlTarget,
        psk_store: Mapping[str, bytes] | None,
        config: NetConfig | None = None,
    ) -> None:
        self.clock = clock
        self.config = config or NetConfig()
        self.authority = AuthorityManager(clock, self.config.authority)
        self.dispatcher = ControlDispatcher(target, self.authority)
        self.plaintext = PlaintextControl(self.dispatcher, self.config.allow_plaintext_ctrl)
        self.telemetry = TelemetryStream(
            clock, self._udp_telemetry_payload, self.config.udp_telemetry_period_us
        )
        self.dtls: DtlsServer | None = None
        self.dtls_dropped_unprovisioned = 0
        # each stream numbers its own datagrams, so a listener can count the ones it missed
        self._udp_seq = 0
        self._dtls_seq = 0
        if psk_store:
            self.provision(psk_store)

    @classmethod
    def for_firmware(
        cls,
        clock: Clock,
        target: ControlTarget,
        settings: PersistedSettings,
        config: FirmwareConfig,
    ) -> NetStack:
        """The stack a booted board runs: PSKs and allow-list from NVS, options from config;
        an unprovisioned board (no robot PSK) serves no DTLS until :meth:`provision`."""
        store = settings.psk_store() if settings.provisioned else None
        return cls(clock, target, store, NetConfig.from_firmware(config, settings.allowlist))

    def provision(self, psk_store: Mapping[str, bytes]) -> None:
        """Start (or re-key) the DTLS server; an unprovisioned board serves no DTLS."""
        if not psk_store:
            raise ValueError("cannot serve DTLS without any PSK identity; provision the board")
        if self.dtls is None:
            self.dtls = DtlsServer(
                psk_store,
                self.clock,
                self.dispatcher,
                self.config.dtls,
                telemetry_payload=self._dtls_telemetry_payload,
            )
        else:
            self.dtls.set_psk_store(psk_store)

    @property
    def datagrams_dropped(self) -> int:
        dtls = 0 if self.dtls is None else self.dtls.counters.dropped
        return (
            dtls
            + self.dispatcher.counters.dropped
            + self.plaintext.datagrams_dropped
            + self.dtls_dropped_unprovisioned
        )

    def _udp_telemetry_payload(self) -> bytes:
        self._udp_seq = (self._udp_seq + 1) & cp.MAX_SEQ
        return self.telemetry_payload(self._udp_seq)

    def _dtls_telemetry_payload(self) -> bytes:
        self._dtls_seq = (self._dtls_seq + 1) & cp.MAX_SEQ
        return self.telemetry_payload(self._dtls_seq)

    def telemetry_payload(self, seq: int = 0) -> bytes:
        """One encoded telemetry datagram of the current state (same bytes on every channel)."""
        return cp.encode(
            build_telemetry(
                self.dispatcher.target.status(),
                seq,
                authority_holder=self.authority.holder_identity(),
                sessions=0 if self.dtls is None else self.dtls.session_count,
                datagrams_dropped=self.datagrams_dropped,
                plaintext_ctrl=self.config.allow_plaintext_ctrl,
            )
        )

    def dtls_datagram(self, addr: Address, data: bytes) -> list[Datagram]:
        if self.dtls is None:
            self.dtls_dropped_unprovisioned += 1
            return []
        return self.dtls.datagram_received(addr, data)

    def command_datagram(self, addr: Address, data: bytes) -> list[Datagram]:
        return self.plaintext.datagram_received(addr, data)

    def poll(self) -> NetPoll:
        dtls = [] if self.dtls is None else self.dtls.poll()
        self.authority.poll()
        return NetPoll(dtls=dtls, telemetry=self.telemetry.poll())

    def next_deadline_us(self) -> int:
        deadline = self.telemetry.next_deadline_us()
        if self.dtls is not None:
            dtls = self.dtls.next_deadline_us()
            if dtls is not None:
                deadline = min(deadline, dtls)
        authority = self.authority.next_deadline_us()
        return deadline if authority is None else min(deadline, authority)

    def counters(self) -> dict[str, int]:
        """Every drop/traffic counter, flat, for the bench API, console and reports."""
        out: dict[str, int] = {}
        if self.dtls is not None:
            out.update({f"dtls.{k}": v for k, v in vars(self.dtls.counters).items()})
            out["dtls.sessions"] = self.dtls.session_count
            out["dtls.handshakes_in_progress"] = self.dtls.handshake_count
        out["dtls.dropped_unprovisioned"] = self.dtls_dropped_unprovisioned
        out.update({f"dispatch.{k}": v for k, v in vars(self.dispatcher.counters).items()})
        out.update({f"plaintext.{k}": v for k, v in vars(self.plaintext.counters).items()})
        out.update({f"authority.{k}": v for k, v in vars(self.authority.counters).items()})
        out["telemetry.udp_sent"] = self.telemetry.sent
        out["dropped_total"] = self.datagrams_dropped
        return out

    def close(self) -> list[Datagram]:
        return [] if self.dtls is None else self.dtls.close()

"""The firmware's micro-ROS node "esp32_node": sensor topics out, /cmd_vel in, safety services,
over an XRCE ClientSession on UART1, driven by the firmware's scheduler and injected clock.

It knows the Firmware's channel API and the XRCE core; nothing of the emulator, ptys or rig.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

from firmware_ref.drivers.ultrasonic import MAX_RANGE_M, MIN_RANGE_M
from firmware_ref.firmware import Firmware
from firmware_ref.motion.mecanum import DEFAULT_GEOMETRY, MecanumGeometry, forward_kinematics
from firmware_ref.safety.clamp import SpeedLimitError
from firmware_ref.safety.state import CmdVelResult
from firmware_ref.scheduler import Scheduler, Timer
from firmware_ref.settings import HARD_SPEED_CAP_MPS
from firmware_ref.uros.transport import UartTx
from firmware_ref.xrce.cdr import CdrError
from firmware_ref.xrce.entities import BEST_EFFORT, RELIABLE, Entity, EntityFactory, Qos
from firmware_ref.xrce.messages import (
    STREAM_ID_BEST_EFFORT,
    STREAM_ID_RELIABLE,
    MessageError,
    ObjectId,
)
from firmware_ref.xrce.session import (
    SAMPLE_IDENTITY_SIZE,
    ClientConfig,
    ClientSession,
    ConnectFailed,
    DataReceived,
    EntityCreated,
    EntityFailed,
    SessionEstablished,
    SessionLost,
    SessionRejected,
    TimeSynced,
)
from firmware_ref.xrce.types import (
    BOOL,
    GET_SPEED_LIMIT,
    IMU,
    ODOMETRY,
    RANGE,
    SET_SPEED_LIMIT,
    STRING,
    TRIGGER,
    TWIST,
    MessageType,
    MessageValueError,
    ServiceType,
)

NODE_NAME = "esp32_node"
UROS_SOURCE = "uros"  # the ``source`` tag every firmware call from this channel carries

# ROS names (docs/uros.md has the table with types and rates)
TOPIC_RANGE = "/ultrasonic/front"
TOPIC_IMU = "/imu/data"
TOPIC_ODOM = "/odom"
TOPIC_ESTOP = "/emergency_stop_state"
TOPIC_SAFETY_STATE = "/safety_state"
TOPIC_CMD_VEL = "/cmd_vel"
SERVICE_CONFIRM_RESET = "/safety/confirm_reset"
SERVICE_RESET = "/safety/reset"
SERVICE_SET_SPEED_LIMIT = "/safety/set_speed_limit"
SERVICE_GET_SPEED_LIMIT = "/safety/get_speed_limit"
SERVICE_NAMES = (
    SERVICE_CONFIRM_RESET,
    SERVICE_RESET,
    SERVICE_SET_SPEED_LIMIT,
    SERVICE_GET_SPEED_LIMIT,
)

# Odometry (704 bytes, two fragments at MTU 512) gets a reliable output stream of its own:
# on a noisy link its frames need many tries, and in the shared 4-slot history they would
# hold back /emergency_stop_state, service replies and CREATEs behind them.
STREAM_ID_RELIABLE_BULK = 0x81

# HC-SR04-class module: about 15 degrees of beam
ULTRASONIC_FOV_RAD = math.radians(15.0)
_DEG_TO_RAD = math.pi / 180.0


@dataclass(frozen=True)
class UrosConfig:
    """Rates and retry timing of the node; every period is on the firmware's clock."""

    node_name: str = NODE_NAME
    poll_period_us: int = 5_000  # the micro-ROS task's spin period (rclc_executor_spin_some)
    range_period_us: int = 100_000  # 10 Hz
    imu_period_us: int = 20_000  # 50 Hz
    odom_period_us: int = 100_000  # 10 Hz: two reliable fragments each at MTU 512
    state_period_us: int = 1_000_000  # /emergency_stop_state and /safety_state keep-alive
    entity_retry_us: int = 200_000  # wait after a failed CREATE before trying it again
    # UART1's TX ring buffer (uart_driver_install tx_buffer_size). Best-effort samples that
    # would not fit are skipped rather than queued, so a sensor asked for more than the wire
    # carries cannot delay /emergency_stop_state, service replies or acknowledgements.
    tx_buffer_bytes: int = 2_048
    # rmw_microxrcedds waits 1 s for a CREATE's STATUS; the reliable stream delivers the
    # CREATE anyway, and on a noisy link (a 230-byte replier CREATE survives 1 % byte errors
    # one try in ten, a heartbeat apart) a short timeout only piles duplicates into the history
    session: ClientConfig = field(default_factory=lambda: ClientConfig(entity_timeout_us=5_000_000))

    def __post_init__(self) -> None:
        for name in (
            "poll_period_us",
            "range_period_us",
            "imu_period_us",
            "odom_period_us",
            "state_period_us",
            "entity_retry_us",
            "tx_buffer_bytes",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or value <= 0:
                raise ValueError(f"UrosConfig.{name} must be a positive integer, got {value!r}")


@dataclass
class UrosNodeStats:
    sessions: int = 0
    sessions_lost: int = 0
    entities_created: int = 0
    entity_failures: int = 0
    published: dict[str, int] = field(default_factory=dict)
    deferred: int = 0  # reliable samples that waited for room in the output history
    cmd_vel_received: int = 0
    cmd_vel_refused: int = 0
    bad_samples: int = 0
    service_calls: int = 0
    sensor_errors: int = 0
    tx_full_skips: int = 0  # best-effort samples skipped: the UART TX buffer was full
    errors: int = 0  # steps abandoned on an exception (reported through on_error)


@dataclass
class _Publisher:
    ros_topic: str
    mt: MessageType
    qos: Qos
    period_us: int
    stream_id: int
    writer: ObjectId | None = None
    next_due_us: int = 0
    pending: bytes | None = None  # latest reliable sample still waiting for history room


@dataclass(frozen=True)
class _Service:
    ros_service: str
    st: ServiceType
    handler: Callable[[dict[str, Any]], dict[str, Any]]


class UrosNode:
    """rclc-style node: one participant, a topic+publisher+datawriter per publication, a
    topic+subscriber+datareader for /cmd_vel, a replier per service, created one at a time.

    The owner feeds UART bytes to :meth:`receive_data`; the node writes through ``uart``.
    It stops by itself when the firmware powers off (its control loop timer is cancelled).
    """

    def __init__(
        self,
        firmware: Firmware,
        scheduler: Scheduler,
        uart: UartTx,
        client_key: bytes,
        config: UrosConfig | None = None,
        geometry: MecanumGeometry = DEFAULT_GEOMETRY,
        on_error: Callable[[str, Exception], None] | None = None,
    ) -> None:
        self.firmware = firmware
        # Without on_error an exception in the node propagates (on the ESP32: a panic and a
        # reboot); with it the step is abandoned, counted and reported, and the next spin goes
        # on (the cmd_vel timeout stops the motors if commands stop arriving).
        self.on_error = on_error
        self.scheduler = scheduler
        self.clock = scheduler.clock
        self.uart = uart
        self.config = cfg = config or UrosConfig()
        self.geometry = geometry
        self.session = ClientSession(replace(cfg.session, client_key=client_key))
        self.stats = UrosNodeStats()
        self.ready = False
        self.time_offset_ns = 0
        self._timer: Timer | None = None
        self._plan: list[tuple[str, Entity]] = []
        self._next_entity = 0
        self._pending_request: int | None = None
        self._retry_at_us: int | None = None
        self._last_estop: bool | None = None
        self._last_state: str | None = None
        self._pose = [0.0, 0.0, 0.0]  # x, y, yaw integrated from the wheel encoders
        self._odom_last_us: int | None = None
        self._tx_backlog_bytes = 0.0  # modelled occupancy of the UART TX buffer
        self._tx_backlog_us = 0
        self._byte_time_us = 10 * 1_000_000 / firmware.config.uart_baud  # 8N1
        self.publishers: dict[str, _Publisher] = {
            TOPIC_RANGE: _Publisher(
                TOPIC_RANGE, RANGE, BEST_EFFORT, cfg.range_period_us, STREAM_ID_BEST_EFFORT
            ),
            TOPIC_IMU: _Publisher(
                TOPIC_IMU, IMU, BEST_EFFORT, cfg.imu_period_us, STREAM_ID_BEST_EFFORT
            ),
            TOPIC_ODOM: _Publisher(
                TOPIC_ODOM, ODOMETRY, RELIABLE, cfg.odom_period_us, STREAM_ID_RELIABLE_BULK
            ),
            TOPIC_ESTOP: _Publisher(
                TOPIC_ESTOP, BOOL, RELIABLE, cfg.state_period_us, STREAM_ID_RELIABLE
            ),
            TOPIC_SAFETY_STATE: _Publisher(
                TOPIC_SAFETY_STATE, STRING, RELIABLE, cfg.state_period_us, STREAM_ID_RELIABLE
            ),
        }
        self.services: dict[str, _Service] = {
            SERVICE_CONFIRM_RESET: _Service(SERVICE_CONFIRM_RESET, TRIGGER, self._srv_confirm),
            SERVICE_RESET: _Service(SERVICE_RESET, TRIGGER, self._srv_reset),
            SERVICE_SET_SPEED_LIMIT: _Service(
                SERVICE_SET_SPEED_LIMIT, SET_SPEED_LIMIT, self._srv_set_limit
            ),
            SERVICE_GET_SPEED_LIMIT: _Service(
                SERVICE_GET_SPEED_LIMIT, GET_SPEED_LIMIT, self._srv_get_limit
            ),
        }
        self.cmd_vel_reader: ObjectId | None = None
        self._repliers: dict[ObjectId, _Service] = {}
        self._build_plan()

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        """Begin logging in to the agent and run the spin timer on the scheduler."""
        if self._timer is not None:
            raise RuntimeError("UrosNode.start() called twice")
        now = self.clock.now_us()
        self.session.connect(now)
        self._timer = self.scheduler.call_every(
            self.config.poll_period_us, self.spin, "uros_spin", first_us=now
        )

    def stop(self) -> None:
        """Stop spinning (power off or a new boot); nothing more goes out on the UART."""
        if self._timer is not None:
            self._timer.cancel()
        self.ready = False

    @property
    def running(self) -> bool:
        return self._timer is not None and not self._timer.cancelled

    def _firmware_alive(self) -> bool:
        timer = self.firmware.control_timer
        return timer is not None and not timer.cancelled

    # -- I/O ---------------------------------------------------------------------------------
    def receive_data(self, data: bytes) -> None:
        """Bytes from the UART: handled at once, so a /cmd_vel reaches the motors without
        waiting for the next spin."""
        self._guarded("receive_data", lambda: self._receive(data))

    def spin(self) -> None:
        """One spin of the micro-ROS task: session timers, entity creation, publishing."""
        self._guarded("spin", self._spin)

    def _guarded(self, where: str, step: Callable[[], None]) -> None:
        if self.on_error is None:
            step()
            return
        try:
            step()
        except Exception as exc:  # reported to the owner, who logs and counts it
            self.stats.errors += 1
            self.on_error(where, exc)

    def _receive(self, data: bytes) -> None:
        if not self.running:
            return
        if not self._firmware_alive():
            self.stop()
            return
        now = self.clock.now_us()
        self.session.receive_data(data, now)
        self._handle_events(now)
        self._flush()

    def _spin(self) -> None:
        if not self._firmware_alive():
            self.stop()
            return
        now = self.clock.now_us()
        self.session.poll(now)
        self._handle_events(now)
        if self.session.established:
            if not self.ready:
                self._advance_creation(now)
            else:
                self._publish_due(now)
        self._flush()

    def _flush(self) -> None:
        out = self.session.data_to_send()
        if out:
            self._tx_drain(self.clock.now_us())
            self._tx_backlog_bytes += len(out)
            self.uart.write(out)

    def _tx_drain(self, now: int) -> float:
        elapsed = now - self._tx_backlog_us
        self._tx_backlog_us = now
        self._tx_backlog_bytes = max(0.0, self._tx_backlog_bytes - elapsed / self._byte_time_us)
        return self._tx_backlog_bytes

    def _tx_room(self, nbytes: int, now: int) -> bool:
        backlog = self._tx_drain(now)
        measured = self.uart.tx_pending()
        if measured is not None:
            # the driver knows better than the model when the wire runs slower than the baud
            backlog = max(backlog, float(measured))
        return backlog + nbytes <= self.config.tx_buffer_bytes

    # -- entities ----------------------------------------------------------------------------
    def _build_plan(self) -> None:
        factory = EntityFactory()
        participant = factory.participant(self.config.node_name)
        plan: list[tuple[str, Entity]] = [("participant", participant)]
        pid = participant.object_id
        for pub in self.publishers.values():
            topic = factory.topic(pid, pub.ros_topic, pub.mt)
            publisher = factory.publisher(pid)
            writer = factory.datawriter(publisher.object_id, topic.object_id, pub.qos)
            pub.writer = writer.object_id
            plan += [(pub.ros_topic, topic), (pub.ros_topic, publisher), (pub.ros_topic, writer)]
        topic = factory.topic(pid, TOPIC_CMD_VEL, TWIST)
        subscriber = factory.subscriber(pid)
        reader = factory.datareader(subscriber.object_id, topic.object_id, RELIABLE)
        self.cmd_vel_reader = reader.object_id
        plan += [(TOPIC_CMD_VEL, topic), (TOPIC_CMD_VEL, subscriber), (TOPIC_CMD_VEL, reader)]
        for service in self.services.values():
            replier = factory.replier(pid, service.ros_service, service.st)
            self._repliers[replier.object_id] = service
            plan.append((service.ros_service, replier))
        self._plan = plan

    def _advance_creation(self, now: int) -> None:
        if self._pending_request is not None:
            return
        if self._retry_at_us is not None and now < self._retry_at_us:
            return
        self._retry_at_us = None
        if self._next_entity < len(self._plan):
            _, entity = self._plan[self._next_entity]
            # reuse|replace: after an agent restart that kept our entities this only says OK
            self._pending_request = self.session.create_entity(
                entity.object_id, entity.representation, now
            )
            return
        # everything exists: continuous delivery for /cmd_vel and the service requests
        assert self.cmd_vel_reader is not None
        self.session.read_data(self.cmd_vel_reader, now, preferred_stream_id=STREAM_ID_RELIABLE)
        for replier in self._repliers:
            self.session.read_data(replier, now, preferred_stream_id=STREAM_ID_RELIABLE)
        self.session.sync_time(now)
        self.ready = True
        for pub in self.publishers.values():
            pub.next_due_us = now
            pub.pending = None

    def _reset_creation(self) -> None:
        self.ready = False
        self._next_entity = 0
        self._pending_request = None
        self._retry_at_us = None
        self._last_estop = None
        self._last_state = None

    # -- events ------------------------------------------------------------------------------
    def _handle_events(self, now: int) -> None:
        for event in self.session.events():
            if isinstance(event, SessionEstablished):
                self.stats.sessions += 1
                self._reset_creation()
                self._advance_creation(now)
            elif isinstance(event, SessionLost | ConnectFailed | SessionRejected):
                if isinstance(event, SessionLost):
                    self.stats.sessions_lost += 1
                self._reset_creation()
            elif isinstance(event, EntityCreated):
                if event.request_id == self._pending_request:
                    self._pending_request = None
                    self._next_entity += 1
                    self.stats.entities_created += 1
                    self._advance_creation(now)
            elif isinstance(event, EntityFailed):
                if event.request_id == self._pending_request:
                    self._pending_request = None
                    self.stats.entity_failures += 1
                    self._retry_at_us = now + self.config.entity_retry_us
            elif isinstance(event, DataReceived):
                self._on_data(event, now)
            elif isinstance(event, TimeSynced):
                self.time_offset_ns = event.offset_ns

    def _on_data(self, event: DataReceived, now: int) -> None:
        if event.object_id == self.cmd_vel_reader:
            try:
                twist = TWIST.decode(event.data)
            except (CdrError, MessageError, MessageValueError, ValueError):
                self.stats.bad_samples += 1
                return
            self.stats.cmd_vel_received += 1
            result = self.firmware.cmd_vel_callback(
                UROS_SOURCE,
                float(twist["linear"]["x"]),
                float(twist["linear"]["y"]),
                float(twist["angular"]["z"]),
            )
            if result is CmdVelResult.NOT_NORMAL:
                self.stats.cmd_vel_refused += 1
            return
        service = self._repliers.get(event.object_id)
        if service is None:
            return
        if len(event.data) < SAMPLE_IDENTITY_SIZE:
            self.stats.bad_samples += 1
            return
        identity, body = event.data[:SAMPLE_IDENTITY_SIZE], event.data[SAMPLE_IDENTITY_SIZE:]
        try:
            request = service.st.request.decode(body)
        except (CdrError, MessageError, MessageValueError, ValueError):
            self.stats.bad_samples += 1
            return
        self.stats.service_calls += 1
        response = service.st.response.encode(service.handler(request))
        # The reply repeats the request's SampleIdentity so the caller can match it. It must
        # not be dropped when the reliable history is full (unacknowledged state samples):
        # the request was already carried out, and the caller's retry would get a different
        # answer ("refused" for a second reset), so it waits for the agent's ACKNACK.
        waiting = self.session.waiting_for_room()
        self.session.write_data(event.object_id, identity + response, now, wait_for_room=True)
        if self.session.waiting_for_room() > waiting:
            self.stats.deferred += 1

    # -- services ----------------------------------------------------------------------------
    def _srv_confirm(self, _request: dict[str, Any]) -> dict[str, Any]:
        result = self.firmware.safety_confirm_reset(UROS_SOURCE)
        return {"success": result.ok, "message": result.value}

    def _srv_reset(self, _request: dict[str, Any]) -> dict[str, Any]:
        result = self.firmware.safety_reset(UROS_SOURCE)
        return {"success": result.ok, "message": result.value}

    def _srv_set_limit(self, request: dict[str, Any]) -> dict[str, Any]:
        limit = float(request["limit_mps"])
        try:
            applied = self.firmware.safety_set_speed_limit(limit, UROS_SOURCE)
        except SpeedLimitError as exc:
            return {"success": False, "message": str(exc)}
        return {"success": True, "message": f"speed limit {applied:g} m/s"}

    def _srv_get_limit(self, _request: dict[str, Any]) -> dict[str, Any]:
        return {
            "limit_mps": self.firmware.safety_get_speed_limit(),
            "hard_cap_mps": HARD_SPEED_CAP_MPS,
        }

    # -- publishing --------------------------------------------------------------------------
    def _publish_due(self, now: int) -> None:
        estop = self.firmware.estop_active
        state = self.firmware.core.status().state.value
        estop_pub = self.publishers[TOPIC_ESTOP]
        state_pub = self.publishers[TOPIC_SAFETY_STATE]
        # safety state first: it must not starve behind odometry in the 4-slot history
        if estop != self._last_estop:
            estop_pub.next_due_us = now
        if state != self._last_state:
            state_pub.next_due_us = now
        others = [p for p in self.publishers.values() if p is not estop_pub and p is not state_pub]
        for pub in (estop_pub, state_pub, *others):
            if pub.pending is not None:
                self._write(pub, pub.pending, now)
                continue
            if now < pub.next_due_us:
                continue
            pub.next_due_us = max(pub.next_due_us + pub.period_us, now + 1)
            sample = self._sample(pub.ros_topic, now, estop, state)
            if sample is not None:
                self._write(pub, sample, now)

    def _write(self, pub: _Publisher, sample: bytes, now: int) -> None:
        assert pub.writer is not None
        # frame overhead: flag, addresses, length, CRC, headers, some escapes
        if not pub.qos.reliable and not self._tx_room(len(sample) + 24, now):
            self.stats.tx_full_skips += 1
            return
        ok = self.session.write_data(pub.writer, sample, now, stream_id=pub.stream_id)
        if ok:
            pub.pending = None
            self.stats.published[pub.ros_topic] = self.stats.published.get(pub.ros_topic, 0) + 1
            if pub.ros_topic == TOPIC_ESTOP:
                self._last_estop = BOOL.decode(sample)["data"]
            elif pub.ros_topic == TOPIC_SAFETY_STATE:
                self._last_state = STRING.decode(sample)["data"]
        elif pub.qos.reliable:
            # keep only the newest: a state topic must end on the current value
            pub.pending = sample
            self.stats.deferred += 1

    def _stamp(self, now: int) -> dict[str, int]:
        t_ns = now * 1000 + self.time_offset_ns
        return {"sec": t_ns // 1_000_000_000, "nanosec": t_ns % 1_000_000_000}

    def _sample(self, topic: str, now: int, estop: bool, state: str) -> bytes | None:
        if topic == TOPIC_ESTOP:
            return BOOL.encode({"data": estop})
        if topic == TOPIC_SAFETY_STATE:
            return STRING.encode({"data": state})
        if topic == TOPIC_RANGE:
            return self._range_sample(now)
        if topic == TOPIC_IMU:
            return self._imu_sample(now)
        if topic == TOPIC_ODOM:
            return self._odom_sample(now)
        raise AssertionError(f"no sampler for {topic}")

    def _range_sample(self, now: int) -> bytes:
        last = self.firmware.ultrasonic.ultrasonic_get_last()
        # REP 117: +inf says "nothing within range"
        value = math.inf if last is None else last
        return RANGE.encode(
            {
                "header": {"stamp": self._stamp(now), "frame_id": "ultrasonic_front"},
                "radiation_type": RANGE.constants["ULTRASOUND"],
                "field_of_view": ULTRASONIC_FOV_RAD,
                "min_range": MIN_RANGE_M,
                "max_range": MAX_RANGE_M,
                "range": value,
                "variance": 0.0,
            }
        )

    def _imu_sample(self, now: int) -> bytes | None:
        imu = self.firmware.imu
        if not imu.ready:
            return None
        try:
            sample = imu.read_sample()
        except OSError:
            self.stats.sensor_errors += 1
            return None
        q = sample.quaternion
        g = sample.gyro_dps
        a = sample.linear_accel_mps2
        return IMU.encode(
            {
                "header": {"stamp": self._stamp(now), "frame_id": "imu_link"},
                "orientation": {"x": q.x, "y": q.y, "z": q.z, "w": q.w},
                "orientation_covariance": [0.0] * 9,
                "angular_velocity": {
                    "x": g.x * _DEG_TO_RAD,
                    "y": g.y * _DEG_TO_RAD,
                    "z": g.z * _DEG_TO_RAD,
                },
                "angular_velocity_covariance": [0.0] * 9,
                # BNO055 linear acceleration: gravity already removed by its fusion
                "linear_acceleration": {"x": a.x, "y": a.y, "z": a.z},
                "linear_acceleration_covariance": [0.0] * 9,
            }
        )

    def _odom_sample(self, now: int) -> bytes:
        twist = forward_kinematics(self.firmware.wheel_speeds, self.geometry)
        if self._odom_last_us is not None:
            dt = (now - self._odom_last_us) / 1e6
            yaw = self._pose[2]
            self._pose[0] += (twist.vx_mps * math.cos(yaw) - twist.vy_mps * math.sin(yaw)) * dt
            self._pose[1] += (twist.vx_mps * math.sin(yaw) + twist.vy_mps * math.cos(yaw)) * dt
            self._pose[2] = math.remainder(yaw + twist.wz_radps * dt, math.tau)
        self._odom_last_us = now
        x, y, yaw = self._pose
        return ODOMETRY.encode(
            {
                "header": {"stamp": self._stamp(now), "frame_id": "odom"},
                "child_frame_id": "base_link",
                "pose": {
                    "pose": {
                        "position": {"x": x, "y": y, "z": 0.0},
                        "orientation": {
                            "x": 0.0,
                            "y": 0.0,
                            "z": math.sin(yaw / 2),
                            "w": math.cos(yaw / 2),
                        },
                    },
                    "covariance": [0.0] * 36,
                },
                "twist": {
                    "twist": {
                        "linear": {"x": twist.vx_mps, "y": twist.vy_mps, "z": 0.0},
                        "angular": {"x": 0.0, "y": 0.0, "z": twist.wz_radps},
                    },
                    "covariance": [0.0] * 36,
                },
            }
        )

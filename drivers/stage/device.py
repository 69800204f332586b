"""Typed device API of the Zaber X-LSQ300B-E01 linear stage.

Units at this API are mm, mm/s and mm/s^2; the wire carries Zaber's integer
"data" units (see :class:`Units`).  Every target is checked against the
configured travel and speed/accel ceilings *before* anything is sent.

Safety rules (also in ``docs/drivers/stage.md``):

* connecting and closing (also on an exception inside ``with``) send ``stop``;
* motion programs only use bounded ``move abs`` steps; :meth:`ZaberStage.move_vel`
  exists for manual use and is never used by :mod:`.programs`;
* a motion reply carrying a fault (``F*``) or ``WL`` raises
  :class:`MovementFailed`; ``WR``/``WH`` raise :class:`NotHomed` after a ``stop``.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

from .errors import (
    CommandRejected,
    MovementFailed,
    NotHomed,
    StageConfigError,
    StageError,
    StageTimeout,
)
from .protocol import FAULT_FLAGS, NO_FLAG, Reply
from .transport import Transport

__all__ = ["X_LSQ300B_E01", "StageConfig", "Units", "ZaberStage", "check_motion_reply"]

log = logging.getLogger(__name__)

#: Zaber's speed unit: data = microsteps/s x 1.6384.
SPEED_FACTOR = 1.6384
#: Zaber's acceleration unit: data = microsteps/s^2 x 1.6384 / 10000.
ACCEL_FACTOR = 1.6384 / 10000.0


@dataclass(frozen=True)
class StageConfig:
    """Configuration of one stage.  See ``docs/drivers/stage.md`` for the values.

    ``microstep_mm`` is the distance of one microstep (one unit of ``pos``).
    With ``verify_microstep`` the driver reads ``limit.max`` at connect and
    refuses (:class:`StageConfigError` on ``microstep_mm``) when
    ``travel_mm / microstep_mm`` disagrees with it by more than 2 %.
    """

    url: str
    microstep_mm: float = 0.047625e-3
    travel_mm: float = 300.0
    max_speed_mm_s: float = 20.0
    max_accel_mm_s2: float = 500.0
    device: int = 1
    axis: int = 1
    timeout_s: float = 1.0
    use_checksum: bool = True
    verify_microstep: bool = True
    poll_interval_s: float = 0.01
    motion_timeout_margin_s: float = 5.0

    def validate(self) -> None:
        positive = ("microstep_mm", "travel_mm", "max_speed_mm_s", "max_accel_mm_s2",
                    "timeout_s", "poll_interval_s")
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise StageConfigError(f"must be a finite number > 0, got {value!r}", field=name)
        if not 1 <= self.device <= 99:
            raise StageConfigError(f"must be 1-99, got {self.device}", field="device")
        if not 1 <= self.axis <= 9:
            raise StageConfigError(f"must be 1-9, got {self.axis}", field="axis")


#: The stage this driver is written for (travel 300 mm).  The microstep size
#: is not verified against a Zaber datasheet here; connect checks it against
#: the device's own ``limit.max`` (see docs).
X_LSQ300B_E01 = {"travel_mm": 300.0, "microstep_mm": 0.047625e-3}


@dataclass(frozen=True)
class Units:
    """mm <-> Zaber data conversions for one microstep size."""

    microstep_mm: float

    def pos_to_data(self, mm: float) -> int:
        return round(mm / self.microstep_mm)

    def data_to_pos(self, data: float) -> float:
        return data * self.microstep_mm

    def speed_to_data(self, mm_s: float) -> int:
        return round(mm_s * SPEED_FACTOR / self.microstep_mm)

    def data_to_speed(self, data: float) -> float:
        return data * self.microstep_mm / SPEED_FACTOR

    def accel_to_data(self, mm_s2: float) -> int:
        return round(mm_s2 * ACCEL_FACTOR / self.microstep_mm)

    def data_to_accel(self, data: float) -> float:
        return data * self.microstep_mm / ACCEL_FACTOR


def check_motion_reply(reply: Reply, command: str) -> Reply:
    """Map a reply to a motion command (or a status poll) onto typed errors."""
    flag = reply.warning
    if flag in ("WR", "WH"):
        raise NotHomed(f"{command!r}: axis not homed (flag {flag}); call home() first", flag=flag)
    if reply.rejected:
        raise CommandRejected(command, reply.data, warning=flag)
    if flag in FAULT_FLAGS or flag.startswith("F"):
        raise MovementFailed(
            f"{command!r}: fault {flag} ({FAULT_FLAGS.get(flag, 'unknown fault')}); "
            "read and clear with warnings()/clear_warnings()", flag=flag)
    if flag == "WL":
        raise MovementFailed(f"{command!r}: unexpected limit trigger (WL)", flag=flag)
    return reply


class ZaberStage:
    """One Zaber stage axis.  Use as a context manager::

        with ZaberStage(StageConfig(url="/dev/ttyUSB0")) as stage:
            stage.home()
            stage.move_abs(150.0)
    """

    def __init__(
        self,
        config: StageConfig,
        *,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        transport: Transport | None = None,
    ) -> None:
        config.validate()
        self.config = config
        self.units = Units(config.microstep_mm)
        self.clock = clock
        self.sleep = sleep
        self.transport = transport or Transport(
            config.url, device=config.device, timeout_s=config.timeout_s,
            use_checksum=config.use_checksum, clock=clock,
        )
        self._speed_mm_s: float | None = None  # cached for motion time bounds
        self._accel_mm_s2: float | None = None

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> ZaberStage:
        """Open the port, ``stop`` the axis, and check the microstep size."""
        self.transport.open()
        try:
            self.stop(wait=False)
            if self.config.verify_microstep:
                self._verify_microstep()
        except BaseException:
            self.transport.close()
            raise
        return self

    def close(self) -> None:
        """``stop`` (best effort) and close the port."""
        try:
            if self.transport.is_open:
                self.stop(wait=False)
        except StageError as exc:
            log.warning("stop on close failed: %s", exc)
        finally:
            self.transport.close()

    def __enter__(self) -> ZaberStage:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ low level
    def command(self, text: str, *, axis: int | None = None) -> Reply:
        """Send ``text``; raise :class:`CommandRejected` on ``RJ``; flags untouched."""
        reply = self.transport.request(text, axis=self.config.axis if axis is None else axis)
        if reply.rejected:
            raise CommandRejected(text, reply.data, warning=reply.warning)
        return reply

    def _motion(self, text: str) -> Reply:
        reply = self.transport.request(text, axis=self.config.axis)
        try:
            return check_motion_reply(reply, text)
        except NotHomed:
            if reply.ok:
                self.stop(wait=False)
            raise

    def get_setting(self, name: str) -> str:
        return self.command(f"get {name}").data

    def _get_number(self, name: str) -> float:
        data = self.get_setting(name).split()
        try:
            return float(data[0])
        except (IndexError, ValueError) as exc:
            raise CommandRejected(f"get {name}", f"unreadable value {data!r}") from exc

    def _verify_microstep(self) -> None:
        limit_max = self._get_number("limit.max")
        expected = self.config.travel_mm / self.config.microstep_mm
        if limit_max <= 0 or abs(limit_max - expected) > 0.02 * expected:
            raise StageConfigError(
                f"{self.config.microstep_mm:g} mm gives {expected:.0f} microsteps for "
                f"{self.config.travel_mm:g} mm travel but the device reports limit.max "
                f"{limit_max:.0f} (microstep {self.config.travel_mm / max(limit_max, 1):g} mm)",
                field="microstep_mm",
            )

    # ------------------------------------------------------------------ checks
    def _check_position(self, mm: float, field: str = "position_mm") -> None:
        if not (math.isfinite(mm) and 0.0 <= mm <= self.config.travel_mm):
            raise StageConfigError(
                f"{mm!r} mm is outside the travel 0..{self.config.travel_mm:g} mm", field=field)

    def _check_speed(self, mm_s: float, field: str = "speed_mm_s") -> None:
        if not (math.isfinite(mm_s) and 0.0 < mm_s <= self.config.max_speed_mm_s):
            raise StageConfigError(
                f"{mm_s!r} mm/s is outside 0 < v <= {self.config.max_speed_mm_s:g} mm/s",
                field=field)
        if self.units.speed_to_data(mm_s) < 1:
            raise StageConfigError(f"{mm_s!r} mm/s rounds to 0 on the wire", field=field)

    def _check_accel(self, mm_s2: float, field: str = "accel_mm_s2") -> None:
        if not (math.isfinite(mm_s2) and 0.0 < mm_s2 <= self.config.max_accel_mm_s2):
            raise StageConfigError(
                f"{mm_s2!r} mm/s^2 is outside 0 < a <= {self.config.max_accel_mm_s2:g} mm/s^2",
                field=field)
        if self.units.accel_to_data(mm_s2) < 1:
            raise StageConfigError(f"{mm_s2!r} mm/s^2 rounds to 0 on the wire", field=field)

    # ------------------------------------------------------------------ motion
    def home(self, *, wait: bool = True, timeout_s: float | None = None) -> None:
        """Move to the home sensor; sets the reference position (clears ``WR``)."""
        reply = self.transport.request("home", axis=self.config.axis)
        if reply.rejected:
            raise CommandRejected("home", reply.data, warning=reply.warning)
        if reply.warning.startswith("F"):
            check_motion_reply(reply, "home")
        if wait:
            self.wait_idle(timeout_s=timeout_s or self._travel_time(self.config.travel_mm))

    def move_abs(self, mm: float, *, wait: bool = True, timeout_s: float | None = None) -> None:
        """Bounded move to absolute ``mm`` (0..travel)."""
        self._check_position(mm)
        start = self.position_mm() if wait and timeout_s is None else None
        self._motion(f"move abs {self.units.pos_to_data(mm)}")
        if wait:
            distance = abs(mm - start) if start is not None else self.config.travel_mm
            self.wait_idle(timeout_s=timeout_s or self._travel_time(distance))

    def move_rel(
        self, delta_mm: float, *, wait: bool = True, timeout_s: float | None = None
    ) -> None:
        """Bounded relative move; the resulting target must lie inside the travel."""
        if not math.isfinite(delta_mm):
            raise StageConfigError(f"{delta_mm!r} is not finite", field="delta_mm")
        here = self.position_mm()
        self._check_position(here + delta_mm, field="delta_mm")
        self._motion(f"move rel {self.units.pos_to_data(delta_mm)}")
        if wait:
            self.wait_idle(timeout_s=timeout_s or self._travel_time(abs(delta_mm)))

    def move_vel(self, speed_mm_s: float) -> None:
        """Open-ended constant-velocity move (sign = direction).

        Manual use only: the device runs until ``stop`` or its travel limit.
        Motion programs never call this (see module docstring).
        """
        if not math.isfinite(speed_mm_s) or speed_mm_s == 0:
            raise StageConfigError(f"{speed_mm_s!r} mm/s must be finite and non-zero",
                                   field="speed_mm_s")
        self._check_speed(abs(speed_mm_s))
        data = self.units.speed_to_data(abs(speed_mm_s))
        self._motion(f"move vel {data if speed_mm_s > 0 else -data}")

    def stop(self, *, wait: bool = True, timeout_s: float | None = None) -> None:
        """Decelerate to a halt (flags are not treated as errors here)."""
        self.command("stop")
        if wait:
            self.wait_idle(timeout_s=timeout_s or self._travel_time(0.0), check=False)

    def estop(self) -> None:
        """Stop at once, ignoring deceleration (use sparingly)."""
        self.command("estop")

    def is_busy(self) -> bool:
        return self.command("").busy

    def wait_idle(self, *, timeout_s: float | None = None, check: bool = True,
                  cancel: Callable[[], bool] | None = None) -> Reply:
        """Poll the axis status until ``IDLE`` (bench/host time from ``clock``).

        With ``check`` a fault or ``WL`` flag raises :class:`MovementFailed`.
        ``cancel`` returning true sends ``stop`` and returns early.
        Sends ``stop`` and raises :class:`StageTimeout` after ``timeout_s`` of
        clock time.
        """
        limit = timeout_s if timeout_s is not None else self._travel_time(self.config.travel_mm)
        deadline = self.clock() + limit
        while True:
            reply = self.command("")
            if check:
                if reply.warning in ("WR", "WH"):
                    pass  # homing in progress shows WR until the reference is set
                else:
                    check_motion_reply(reply, "wait_idle")
            if not reply.busy:
                return reply
            if cancel is not None and cancel():
                self.stop(wait=False)
                return reply
            if self.clock() >= deadline:
                self.stop(wait=False)
                raise StageTimeout(f"axis still BUSY after {limit:g} s; sent stop")
            self.sleep(self.config.poll_interval_s)

    def _travel_time(self, distance_mm: float) -> float:
        if self._speed_mm_s is None:
            self._speed_mm_s = self.get_max_speed_mm_s()
        if self._accel_mm_s2 is None:
            self._accel_mm_s2 = self.get_accel_mm_s2()
        speed = max(self._speed_mm_s, 1e-9)
        accel = max(self._accel_mm_s2, 1e-9)
        return distance_mm / speed + 2 * speed / accel + self.config.motion_timeout_margin_s

    # ------------------------------------------------------------------ readings
    def position_mm(self) -> float:
        return self.units.data_to_pos(self._get_number("pos"))

    def encoder_position_mm(self) -> float:
        """``encoder.pos`` (E01 variant: built-in motor encoder), same units as ``pos``.

        Raises :class:`CommandRejected` (``BADCOMMAND``) on a device without encoder.
        """
        return self.units.data_to_pos(self._get_number("encoder.pos"))

    def get_max_speed_mm_s(self) -> float:
        return self.units.data_to_speed(self._get_number("maxspeed"))

    def set_max_speed_mm_s(self, mm_s: float) -> None:
        self._check_speed(mm_s)
        self.command(f"set maxspeed {self.units.speed_to_data(mm_s)}")
        self._speed_mm_s = None

    def get_accel_mm_s2(self) -> float:
        return self.units.data_to_accel(self._get_number("accel"))

    def set_accel_mm_s2(self, mm_s2: float) -> None:
        self._check_accel(mm_s2)
        self.command(f"set accel {self.units.accel_to_data(mm_s2)}")
        self._accel_mm_s2 = None

    def warnings(self) -> frozenset[str]:
        """All active flags (``warnings``: reply data is ``NN FL FL ...``)."""
        return _parse_warnings(self.command("warnings").data)

    def clear_warnings(self) -> frozenset[str]:
        """Clear the clearable flags; returns the flags active before clearing."""
        return _parse_warnings(self.command("warnings clear").data)

    def system_reset(self) -> None:
        """Reset the whole device (position reference is lost: home afterwards)."""
        self.command("system reset", axis=0)
        self._speed_mm_s = self._accel_mm_s2 = None


def _parse_warnings(data: str) -> frozenset[str]:
    words = data.split()
    if not words:
        return frozenset()
    flags = [w for w in words[1:] if w != NO_FLAG] if words[0].isdigit() else words
    return frozenset(flags)



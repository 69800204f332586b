"""The real transport and device API against the emulator (pty and URL handler)."""

from __future__ import annotations

import logging

import pytest

from fsitrack.drivers.errors import DeviceLost, DeviceTimeout, ProtocolError
from fsitrack.drivers.stage import (
    ChecksumMismatch,
    CommandRejected,
    MovementFailed,
    NotHomed,
    StageConfigError,
    StageLost,
    StageTimeout,
    ZaberStage,
)
from fsitrack.sim.zaber_emulator import ZaberEmulator

MICROSTEP_MM = 0.047625e-3


def _texts(emulator: ZaberEmulator) -> list[str]:
    return [c.text for c in emulator.received]


def test_connect_sends_stop_first_and_close_sends_stop(port_url, bench, emulator, config_for):
    stage = ZaberStage(config_for(port_url), clock=bench.clock.now, sleep=bench.clock.sleep)
    with stage:
        assert _texts(emulator)[0] == "stop"
        n = len(emulator.received)
    assert _texts(emulator)[n:] == ["stop"]


def test_home_move_and_position(stage: ZaberStage, emulator: ZaberEmulator, bench) -> None:
    assert "WR" in stage.warnings()
    stage.home()
    assert "WR" not in stage.warnings()
    assert stage.position_mm() == pytest.approx(0.0)
    t0 = bench.clock.now()
    stage.move_abs(150.0)
    assert bench.clock.now() > t0  # bench time passed while waiting
    assert stage.position_mm() == pytest.approx(150.0, abs=MICROSTEP_MM)
    assert emulator.position_mm() == pytest.approx(150.0, abs=MICROSTEP_MM)
    assert stage.encoder_position_mm() == pytest.approx(150.0, abs=MICROSTEP_MM)
    stage.move_rel(-25.0)
    assert stage.position_mm() == pytest.approx(125.0, abs=MICROSTEP_MM)
    moves = [c for c in emulator.received if c.text.startswith("move abs")]
    assert moves[-1].text == f"move abs {round(150.0 / MICROSTEP_MM)}"
    assert moves[-1].message_id is not None and moves[-1].had_checksum


def test_speed_and_accel_conversion(stage: ZaberStage, emulator: ZaberEmulator) -> None:
    stage.set_max_speed_mm_s(12.5)
    assert emulator.maxspeed == round(12.5 * 1.6384 / MICROSTEP_MM)
    assert stage.get_max_speed_mm_s() == pytest.approx(12.5, rel=1e-6)
    stage.set_accel_mm_s2(200.0)
    assert emulator.accel == round(200.0 * 1.6384 / 10000 / MICROSTEP_MM)
    assert stage.get_accel_mm_s2() == pytest.approx(200.0, rel=1e-4)


def test_move_time_follows_trapezoid(stage: ZaberStage, bench) -> None:
    stage.home()
    stage.set_max_speed_mm_s(10.0)
    stage.set_accel_mm_s2(100.0)
    t0 = bench.clock.now()
    stage.move_abs(50.0)
    elapsed = bench.clock.now() - t0
    expected = 50.0 / 10.0 + 10.0 / 100.0  # cruise + one accel/decel pair
    assert expected <= elapsed <= expected + 3 * stage.config.poll_interval_s


@pytest.mark.parametrize(
    ("call", "field"),
    [
        (lambda s: s.move_abs(300.5), "position_mm"),
        (lambda s: s.move_abs(-0.1), "position_mm"),
        (lambda s: s.move_abs(float("nan")), "position_mm"),
        (lambda s: s.move_rel(1000.0), "delta_mm"),
        (lambda s: s.set_max_speed_mm_s(51.0), "speed_mm_s"),
        (lambda s: s.set_max_speed_mm_s(0.0), "speed_mm_s"),
        (lambda s: s.set_accel_mm_s2(1e6), "accel_mm_s2"),
        (lambda s: s.move_vel(0.0), "speed_mm_s"),
    ],
)
def test_limits_enforced_before_sending(stage, emulator, call, field) -> None:
    before = len(emulator.received)
    with pytest.raises(StageConfigError) as info:
        call(stage)
    assert info.value.field == field
    sent = _texts(emulator)[before:]
    assert not any(t.startswith(("move", "set")) for t in sent)


def test_wrong_microstep_refused_at_connect(port_url, bench, config_for) -> None:
    with pytest.raises(StageConfigError) as info:
        ZaberStage(config_for(port_url, microstep_mm=0.1e-3), clock=bench.clock.now,
                   sleep=bench.clock.sleep).open()
    assert info.value.field == "microstep_mm"


def test_bad_config_names_field(config_for) -> None:
    with pytest.raises(StageConfigError) as info:
        ZaberStage(config_for("/dev/null", travel_mm=-1.0))
    assert info.value.field == "travel_mm"


def test_rejections_are_typed(stage: ZaberStage) -> None:
    with pytest.raises(CommandRejected) as info:
        stage.command("frobnicate")
    assert info.value.reason == "BADCOMMAND" and isinstance(info.value, ProtocolError)
    with pytest.raises(CommandRejected) as info:
        stage.command("system reset", axis=1)
    assert info.value.reason == "DEVICEONLY"
    with pytest.raises(CommandRejected) as info:
        stage.command("get pos", axis=2)
    assert info.value.reason == "BADAXIS"
    stage.home()
    stage.command("tools parking park")
    with pytest.raises(CommandRejected) as info:
        stage.move_abs(10.0)
    assert info.value.reason == "PARKED"


def test_motion_without_reference_raises_not_homed(stage, emulator) -> None:
    with pytest.raises(NotHomed) as info:
        stage.move_abs(120.0)
    assert info.value.flag == "WR"
    assert _texts(emulator)[-1] == "stop"  # the driver stopped the unreferenced move


def test_stall_fault(stage: ZaberStage, emulator: ZaberEmulator) -> None:
    stage.home()
    emulator.stall_at(40.0)
    with pytest.raises(MovementFailed) as info:
        stage.move_abs(80.0)
    assert info.value.flag == "FS"
    assert stage.position_mm() == pytest.approx(40.0, abs=1e-3)
    assert "FS" in stage.warnings()
    assert "FS" in stage.clear_warnings()
    assert "FS" not in stage.warnings()
    stage.move_abs(10.0)  # usable again after clearing
    assert stage.position_mm() == pytest.approx(10.0, abs=MICROSTEP_MM)


def test_limit_hit(stage: ZaberStage, emulator: ZaberEmulator) -> None:
    stage.home()
    emulator.limit_hit_at(20.0)
    with pytest.raises(MovementFailed) as info:
        stage.move_abs(30.0)
    assert info.value.flag == "WL"


def test_stop_motion_stops_the_move_under_way_where_it_is_then(stage, emulator, bench) -> None:
    stage.home()
    stage.move_abs(80.0, wait=False)
    t = bench.clock.now() + 0.2
    planned = emulator.position_mm(t + 0.005)  # where the unchanged plan has the stage 5 ms later
    assert 0.0 < planned < 80.0
    emulator.stop_motion(at=t, flag="FS")
    with pytest.raises(MovementFailed) as info:
        stage.wait_idle()
    assert info.value.flag == "FS"
    assert stage.position_mm() == pytest.approx(planned, abs=1e-3)


def test_stop_motion_with_nothing_moving_stops_the_next_move(stage, emulator) -> None:
    stage.home()
    emulator.stop_motion(flag="WL")
    with pytest.raises(MovementFailed) as info:
        stage.move_abs(30.0)
    assert info.value.flag == "WL"
    assert 0.0 < stage.position_mm() < 1.0  # 5 ms into the move, from rest


def test_critical_fault_flag(stage: ZaberStage, emulator: ZaberEmulator) -> None:
    stage.home()
    emulator.raise_flag("FF")
    with pytest.raises((MovementFailed, CommandRejected)):
        stage.move_abs(30.0)
    assert "FF" in stage.warnings()


def test_garbage_lines_skipped_and_logged(stage, emulator, caplog) -> None:
    emulator.inject_garbage(b"\x00\xffxx!!garbage\r\n@99 nonsense\r\n")
    with caplog.at_level(logging.WARNING, logger="fsitrack.drivers.stage.transport"):
        assert stage.position_mm() == pytest.approx(100.0, abs=MICROSTEP_MM)
    assert stage.transport.garbage_count >= 2
    assert any("garbage" in r.getMessage() for r in caplog.records)


def test_a_timeout_says_when_its_request_was_asked_for(stage, emulator, bench) -> None:
    """On the stage's clock (bench time here), taken when the caller asked: a run uses it to
    tell a stage lost during the acquisition from one lost after its last sample."""
    stage.home()  # bench time passes while homing
    emulator.silence()
    asked = bench.clock.now()
    assert asked > 0
    with pytest.raises(StageTimeout) as info:
        stage.position_mm()
    assert info.value.asked_at == asked == pytest.approx(bench.clock.now())


def test_silence_times_out(stage: ZaberStage, emulator: ZaberEmulator) -> None:
    emulator.silence()
    with pytest.raises(StageTimeout) as info:
        stage.position_mm()
    assert isinstance(info.value, DeviceTimeout)
    emulator.silence(False)
    assert stage.position_mm() == pytest.approx(100.0, abs=MICROSTEP_MM)  # late reply dropped


def test_corrupted_reply_is_checksum_error(stage: ZaberStage, emulator: ZaberEmulator) -> None:
    emulator.corrupt_next_checksum()
    with pytest.raises(ChecksumMismatch):
        stage.position_mm()
    emulator.comm_checksum = True  # replies carry checksums: they are verified and accepted
    assert stage.position_mm() == pytest.approx(100.0, abs=MICROSTEP_MM)


def test_alerts_are_queued(stage: ZaberStage, emulator: ZaberEmulator) -> None:
    stage.command("set comm.alert 1")
    stage.home()
    stage.transport.poll()
    alerts = stage.transport.alerts()
    assert alerts and alerts[-1].status == "IDLE"


def test_system_reset_loses_reference(stage: ZaberStage) -> None:
    stage.home()
    stage.system_reset()
    assert "WR" in stage.warnings()


def test_estop(stage: ZaberStage, emulator: ZaberEmulator, bench) -> None:
    stage.home()
    stage.move_abs(200.0, wait=False)
    bench.clock.sleep(1.0)
    stage.estop()
    here = emulator.position_mm()
    assert 0.0 < here < 200.0
    assert not stage.is_busy()


def test_port_vanished_pty(pty_server, bench, config_for) -> None:
    stage = ZaberStage(config_for(pty_server.path), clock=bench.clock.now,
                       sleep=bench.clock.sleep).open()
    pty_server.vanish()
    with pytest.raises(StageLost) as info:
        stage.position_mm()
    assert isinstance(info.value, DeviceLost)
    with pytest.raises(StageLost):
        stage.position_mm()
    stage.close()  # does not raise


def test_port_vanished_url(url_url, emulator, bench, config_for) -> None:
    stage = ZaberStage(config_for(url_url), clock=bench.clock.now, sleep=bench.clock.sleep)
    stage.open()
    emulator.vanish()
    with pytest.raises(StageLost):
        stage.position_mm()
    stage.close()


def test_missing_port_is_lost(config_for) -> None:
    with pytest.raises(StageLost):
        ZaberStage(config_for("/dev/does-not-exist-zaber")).open()

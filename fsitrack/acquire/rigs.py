"""Rig factories: the one place that knows which devices a configuration means.

``rig_factory(cfg)`` returns a zero-argument callable opening an
:class:`~fsitrack.acquire.rig.OpenRig` per run (and closing it after): the
embedded simulated bench when every device is ``sim``, the real ViALUX module
(DLP7000), USB-6341 and Zaber stage when every device is ``real``, or the real stage in
front of the simulated optics.  This module and the CLI are the only places
that import :mod:`fsitrack.sim` (an import-linter contract checks it).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from fsitrack.acquire.rig import HostClock, OpenRig
from fsitrack.config import ServiceConfig


def sim_rig_factory(bench_config: dict, rate_hz: float = 20_000.0, serial: str = "url",
                    on_bench: Callable[[Any], None] | None = None, timing: dict | None = None,
                    on_rig: Callable[[Any], None] | None = None, **simrig_kwargs: Any):
    """A factory of rigs on a fresh simulated bench (one bench per run).

    ``on_bench(bench)`` is called with each new bench before its fakes are made,
    ``on_rig(sim_rig)`` once they are attached and the drivers open (before the
    stage homes), so tests, the reliability matrix and the daemon's ``sim.fault``
    (:mod:`fsitrack.sim.faults`) can inject faults.
    """
    from fsitrack.sim.bench import Bench, SimRig

    @contextlib.contextmanager
    def open_rig() -> Iterator[OpenRig]:
        bench = Bench.from_config(bench_config)
        if on_bench is not None:
            on_bench(bench)
        try:
            with SimRig(bench, serial=serial, **simrig_kwargs) as rig:
                if on_rig is not None:
                    on_rig(rig)
                o = bench.optics
                rig.stage.home()
                yield OpenRig(rig.dmd, rig.daq, rig.stage, bench.clock, o.M, o.N, o.upsample,
                              o.dmd_x0, o.dmd_y0, rate_hz, mapping=bench.mapping.fov_px, bench=bench,
                              timing=timing, view_mm=bench.view_mm())
        finally:
            bench.release()  # its slot caches now, not when the cyclic GC gets to the bench

    return open_rig


def bench_full_entry_volts(cfg: ServiceConfig) -> float | None:
    """The simulated bench's own full-entry signal (:meth:`fsitrack.sim.bench.Bench.full_entry_volts`)
    when every device is simulated, else ``None`` (a real rig's is measured by ``fsitrack level``)."""
    if not all_simulated(cfg):
        return None
    from fsitrack.sim.bench import Bench

    return float(Bench.from_config(cfg.to_bench_dict()).full_entry_volts())


def all_simulated(cfg: ServiceConfig) -> bool:
    d = cfg.devices
    return {d.dmd.kind, d.daq.kind, d.stage.kind} == {"sim"}


def rig_factory(cfg: ServiceConfig, **sim_hooks: Any):
    """Rigs for this configuration: the embedded bench when every device is sim, else the real ones.

    ``sim_hooks`` (``on_bench``, ``on_rig``) go to the embedded bench's factory (fault injection)."""
    kinds = {cfg.devices.dmd.kind, cfg.devices.daq.kind, cfg.devices.stage.kind}
    if kinds == {"sim"}:
        from fsitrack.sim.zaber_emulator import EmulatorSettings

        st, dmd = cfg.devices.stage, cfg.devices.dmd
        hooks = dict(sim_hooks)
        if dmd.faults is not None:
            hooks["on_bench"] = _config_dmd_faults(dmd.faults, hooks.get("on_bench"))
        return sim_rig_factory(
            cfg.to_bench_dict(), rate_hz=cfg.optics.pattern_rate_hz,
            daq_config=cfg.to_daq_config(),
            stage_config={"max_speed_mm_s": st.max_speed_mm_s, "max_accel_mm_s2": st.max_accel_mm_s2,
                          "expected_device_id": st.expected_device_id},
            emulator_settings=EmulatorSettings(max_speed_limit_mm_s=st.max_speed_mm_s,
                                               accel_mm_s2=st.max_accel_mm_s2),
            timing=cfg.devices.daq.timing.model_dump(),
            dmd_module=dmd.module, dmd_capacity=dmd.memory_pictures, dmd_options=dmd.driver_kwargs(),
            **hooks,
        )
    if kinds == {"real"}:
        return real_rig_factory(cfg)
    d = cfg.devices
    if (d.dmd.kind, d.daq.kind, d.stage.kind) == ("sim", "sim", "real"):
        return real_stage_sim_optics_factory(cfg)
    raise ValueError(
        f"devices dmd={d.dmd.kind}, daq={d.daq.kind}, stage={d.stage.kind}: a simulated DAQ only sees "
        "the simulated DMD's sync and a real DAQ only a real DMD's, so the DMD and the DAQ must be both "
        "real or both sim; with both sim the stage may be real or sim")


def sim_faults(cfg: ServiceConfig):
    """The simulated bench's device-fault arming for ``sim.fault`` (:class:`fsitrack.sim.faults.
    FaultArming`: runs open their rigs through its hooks), or ``None`` unless every device is
    simulated: a real rig has no faults to arm."""
    if not all_simulated(cfg):
        return None
    from fsitrack.sim.faults import FaultArming

    return FaultArming()


def _config_dmd_faults(faults, then=None):
    """``on_bench`` arming ``[devices.dmd.faults]`` on the ALP fake of every rig the daemon
    opens (probes included), pictures counted over that rig's uploads from 0."""

    def on_bench(bench) -> None:
        if then is not None:
            then(bench)
        attach = bench.attach_dmd

        def attach_and_arm(fake) -> None:
            attach(fake)
            if faults.remove_at_picture is not None:
                fake.remove_at_picture(faults.remove_at_picture)
            if faults.comm_error_call is not None:
                fake.comm_error(faults.comm_error_call, faults.comm_error_times)
            if faults.reserve_pictures:
                fake.reserve_memory(faults.reserve_pictures)

        bench.attach_dmd = attach_and_arm

    return on_bench


def real_stage_sim_optics_factory(cfg: ServiceConfig):
    """A real Zaber stage carrying the simulated object past the simulated DMD and photodiode.

    The bench runs on its real-time clock and follows the stage's polled position
    (documented in docs/service.md): a way to exercise the stage and the whole
    service before the optics are on the table.
    """
    from fsitrack.drivers.stage import ZaberStage
    from fsitrack.sim.bench import Bench, SimRig

    @contextlib.contextmanager
    def open_rig():
        bench_cfg = cfg.to_bench_dict()
        bench_cfg["clock"] = "realtime"  # a real stage moves in real time
        bench = Bench.from_config(bench_cfg)
        with contextlib.ExitStack() as st:
            st.callback(bench.release)  # last: its slot caches now, not when the cyclic GC runs
            stage = st.enter_context(ZaberStage(cfg.to_stage_config(), clock=bench.clock.now))
            d = cfg.devices.dmd
            rig = st.enter_context(SimRig(bench, daq_config=cfg.to_daq_config(), real_stage=stage,
                                          dmd_module=d.module, dmd_capacity=d.memory_pictures,
                                          dmd_options=d.driver_kwargs()))
            o = bench.optics
            yield OpenRig(rig.dmd, rig.daq, stage, bench.clock, o.M, o.N, o.upsample, o.dmd_x0, o.dmd_y0,
                          cfg.optics.pattern_rate_hz, mapping=bench.mapping.fov_px, bench=bench,
                          timing=cfg.devices.daq.timing.model_dump())

    return open_rig


def real_rig_factory(cfg: ServiceConfig):
    """Rigs on the real ViALUX module, USB-6341 and Zaber stage (opened per run, closed after)."""
    from fsitrack.drivers.daq import Usb6341
    from fsitrack.drivers.stage import ZaberStage

    @contextlib.contextmanager
    def open_rig():
        with contextlib.ExitStack() as st:
            dmd = st.enter_context(cfg.to_dmd())
            daq = st.enter_context(Usb6341(cfg.to_daq_config()))
            stage = st.enter_context(ZaberStage(cfg.to_stage_config()))
            o = cfg.optics
            yield OpenRig(dmd, daq, stage, HostClock(), o.M, o.N, o.upsample, o.dmd_x0, o.dmd_y0,
                          o.pattern_rate_hz, mapping=_calibrated_mapping(cfg),
                          timing=cfg.devices.daq.timing.model_dump())

    return open_rig


def _calibrated_mapping(cfg: ServiceConfig):
    """Stage mm -> FOV px from a stored ``fsitrack calibrate`` result, when there is one."""
    from fsitrack.io.calibration import calibration_path, load_calibration

    path = calibration_path(cfg)
    if not Path(path).exists():
        return None
    return load_calibration(path).stage_to_fov  # a damaged file is an error worth seeing

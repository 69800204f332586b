"""The DAQ fake itself: generated stubs, injection point, device behaviour seen through nidaqmx."""

from __future__ import annotations

import inspect

import nidaqmx
import nidaqmx.utils
import numpy as np
import pytest
from nidaqmx._base_interpreter import BaseInterpreter
from nidaqmx.constants import AcquisitionType, Edge
from nidaqmx.errors import DaqError, DaqReadError
from nidaqmx.stream_readers import AnalogSingleChannelReader

from fsitrack.sim.daq_interpreter import FakeDaqInterpreter, NotSimulatedError, installed

HAND_WRITTEN = {
    name
    for name, member in vars(FakeDaqInterpreter).items()
    if name in BaseInterpreter.__abstractmethods__
}
STUBBED = sorted(set(BaseInterpreter.__abstractmethods__) - HAND_WRITTEN)


def test_fake_is_concrete_and_mostly_generated():
    assert not getattr(FakeDaqInterpreter, "__abstractmethods__", frozenset())
    assert len(BaseInterpreter.__abstractmethods__) > 300
    assert len(STUBBED) > 300
    assert len(HAND_WRITTEN) < 40
    assert set(STUBBED) <= FakeDaqInterpreter.GENERATED_STUBS


@pytest.mark.parametrize("name", STUBBED)
def test_every_unimplemented_method_names_itself(name, bench):
    fake = FakeDaqInterpreter(bench)
    member = inspect.getattr_static(FakeDaqInterpreter, name)
    with pytest.raises(NotImplementedError, match=rf"\.{name}\(\)"):
        if isinstance(member, property):
            getattr(fake, name)
        else:
            getattr(fake, name)(None, None, None)


def test_unimplemented_through_a_real_task(bench):
    fake = FakeDaqInterpreter(bench)
    with installed(fake), nidaqmx.Task("t") as task:
        with pytest.raises(NotSimulatedError, match="create_ao_voltage_chan"):
            task.ao_channels.add_ao_voltage_chan("Dev1/ao0")
        task.ai_channels.add_ai_voltage_chan("Dev1/ai0")
        with pytest.raises(
            NotImplementedError, match=r"get_timing_attribute_double\(attribute=0x1303\)"
        ):
            _ = task.timing.samp_clk_timebase_rate


def test_installed_swaps_select_interpreter_and_restores_it(bench):
    original = nidaqmx.utils._select_interpreter
    fake = FakeDaqInterpreter(bench)
    with installed(fake):
        assert nidaqmx.utils._select_interpreter() is fake
        with nidaqmx.Task("named") as task:
            assert task._interpreter is fake
            assert task.name == "named"
        assert fake.tasks["named"].cleared
        assert fake.calls[:1] == ["create_task"]
    assert nidaqmx.utils._select_interpreter is original


def test_fake_coerces_an_unsupported_range_like_daqmx(bench):
    """Why the driver refuses +-2 V: DAQmx would silently widen it to +-5 V."""
    fake = FakeDaqInterpreter(bench)
    with installed(fake), nidaqmx.Task("t") as task:
        task.ai_channels.add_ai_voltage_chan("Dev1/ai0", min_val=-2.0, max_val=2.0)
        assert fake.task("t").channels[0].range_v == 5.0
    with installed(fake), nidaqmx.Task("u") as task:
        with pytest.raises(DaqError) as info:
            task.ai_channels.add_ai_voltage_chan("Dev1/ai0", min_val=-20.0, max_val=20.0)
        assert info.value.error_code == -200077


def test_buffer_size_attribute_round_trip(bench):
    fake = FakeDaqInterpreter(bench)
    with installed(fake), nidaqmx.Task("t") as task:
        task.ai_channels.add_ai_voltage_chan("Dev1/ai0")
        task.timing.cfg_samp_clk_timing(50_000, sample_mode=AcquisitionType.CONTINUOUS)
        assert task.in_stream.input_buf_size == 100_000  # DAQmx default for 10k..1M S/s
        task.in_stream.input_buf_size = 123_456
        assert task.in_stream.input_buf_size == 123_456
        assert fake.task("t").buffer_size == 123_456


def test_read_timeout_is_the_real_code_with_partial_samples(make_rig):
    rig = make_rig(n_edges=150)
    fake = rig.fake
    with nidaqmx.Task("t") as task:
        task.ai_channels.add_ai_voltage_chan("Dev1/ai0", min_val=-5, max_val=5)
        task.timing.cfg_samp_clk_timing(
            20_000, source="/Dev1/PFI0", sample_mode=AcquisitionType.CONTINUOUS
        )
        task.start()
        buf = np.zeros(200)
        reader = AnalogSingleChannelReader(task.in_stream)
        with pytest.raises(DaqReadError) as info:
            reader.read_many_sample(buf, 200, timeout=0.5)
        assert info.value.error_code == -200284
        assert info.value.samps_per_chan_read == 150
        assert fake.task("t").read_position == 150


def test_too_long_records_lose_edges_like_the_hardware(make_rig):
    """A record longer than the pattern period makes the device ignore the next edge."""
    rig = make_rig(n_edges=100)
    with nidaqmx.Task("t") as task:
        task.ai_channels.add_ai_voltage_chan("Dev1/ai0", min_val=-5, max_val=5)
        task.timing.cfg_samp_clk_timing(
            500_000, sample_mode=AcquisitionType.FINITE, samps_per_chan=30
        )  # 60 us > 50 us per pattern
        task.triggers.start_trigger.cfg_dig_edge_start_trig("/Dev1/PFI0", Edge.RISING)
        task.triggers.start_trigger.retriggerable = True
        task.in_stream.input_buf_size = 10_000  # a finite task's default buffer is one record
        task.start()
        buf = np.zeros(1500)
        AnalogSingleChannelReader(task.in_stream).read_many_sample(buf, 1500, timeout=1.0)
        assert rig.fake.task("t").source.ignored_edges == 50


def test_device_removed_raises_real_code_on_every_call(make_rig):
    rig = make_rig()
    rig.fake.faults.remove_device(at=0.0)
    with nidaqmx.Task("t") as task:
        with pytest.raises(DaqError) as info:
            task.ai_channels.add_ai_voltage_chan("Dev1/ai0")
        assert info.value.error_code == -201003


# --- delivery tap (what the soak compares stored samples with) ------------------------------
def _stream(acq):
    values = [b.values for b in acq.blocks(timeout=30)]
    return np.concatenate(values) if values else np.empty(0)


def test_tap_reports_every_value_read_and_its_digest(make_rig):
    from fsitrack.sim.daq_interpreter import samples_digest

    records: list[dict] = []
    rig = make_rig(fake_kwargs={"tap": records.append}, n_edges=5000)
    values = _stream(rig.daq.acquire_per_pattern(20_000.0, n_patterns=5000))
    assert values.size == 5000
    # one record per task, written when the driver clears it (at the end of the stream)
    [rec] = records
    assert rec["clock"] == "external"
    assert rec["samples"] == 5000 and rec["sha256"] == samples_digest(values)
    assert "per_pattern" in rec["task"] and rec["end_time"] >= rec["start_time"]


def test_tap_counts_a_read_cut_short_and_the_environment_names_a_file(make_rig, tmp_path, monkeypatch):
    """Fewer edges than asked: the timed-out read's partial samples were delivered too."""
    import json

    from fsitrack.drivers.daq import DaqTimeout
    from fsitrack.sim.daq_interpreter import TAP_ENV, samples_digest

    path = tmp_path / "tap.jsonl"
    monkeypatch.setenv(TAP_ENV, str(path))
    rig = make_rig(n_edges=3100)
    acq = rig.daq.acquire_per_pattern(20_000.0, n_patterns=5000)
    got = []
    with pytest.raises(DaqTimeout):
        for b in acq.blocks(timeout=30):
            got.append(b.values)
    values = np.concatenate(got)
    [rec] = [json.loads(line) for line in path.read_text().splitlines()]
    assert rec["samples"] == values.size == 3100
    assert rec["sha256"] == samples_digest(values)
